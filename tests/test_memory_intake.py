"""A robot's memory intake counts every real memory in the episode it belongs to, whenever it
arrives, and refuses a send time that no process of the run could have written (in-process)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from swarm_runtime import codec
from swarm_runtime.config import RunConfig
from swarm_runtime.faults import FaultModel
from swarm_runtime.memory_intake import MAX_CLOCK_AHEAD_NS, MAX_MEMORY_AGE_NS, MemoryIntake
from swarm_runtime.wire_spec import WireSpec

WIRE = WireSpec.default()


def _intake(episodes: int = 3) -> tuple[MemoryIntake, RunConfig]:
    cfg = RunConfig(robots=3, faults="clean", steps=10, episodes=episodes, run_id="intake")
    return MemoryIntake(0, cfg), cfg


def _open(intake: MemoryIntake, cfg: RunConfig, episode: int) -> None:
    intake.start_episode(episode, FaultModel(cfg.fault, cfg.seed, episode, cfg.steps, cfg.ticks_per_step), [1, 2])


def _memory(intake: MemoryIntake, sender: int, episode: int, step: int, sent_ns: int | None = None) -> bytes:
    sent_ns = time.time_ns() if sent_ns is None else sent_ns
    return codec.encode_memory(intake.rh, sender, episode, step, sent_ns, np.ones(WIRE.memory_width, np.float32),
                               spec=WIRE)


def test_a_last_step_memory_arriving_after_the_next_episode_began_is_still_counted():
    # Whether a neighbour's memory of an episode's last step comes before or after this robot
    # starts the next episode is timing; the run's counters must not depend on it.
    in_time, late = _intake(), _intake()
    for intake, cfg in (in_time, late):
        _open(intake, cfg, 0)
        intake.file(_memory(intake, 1, 0, 8), 1)
    in_time[0].file(_memory(in_time[0], 1, 0, 9), 1)
    _open(in_time[0], in_time[1], 1)
    _open(late[0], late[1], 1)
    late[0].file(_memory(late[0], 1, 0, 9), 1)  # after episode 1 began
    totals = [intake.run_totals() for intake, _ in (in_time, late)]
    assert totals[0][0] == totals[1][0] == {}
    assert totals[0][1] == totals[1][1] and totals[1][1][1]["received"] == 2
    assert len(totals[0][2]) == len(totals[1][2]) == 2


def test_a_memory_two_episodes_old_is_counted_as_stale():
    intake, cfg = _intake()
    _open(intake, cfg, 0)
    _open(intake, cfg, 1)
    _open(intake, cfg, 2)
    intake.file(_memory(intake, 1, 0, 9), 1)
    rejected, links, latencies = intake.run_totals()
    assert rejected == {"stale_episode": 1} and links == {} and latencies == []


@pytest.mark.parametrize("offset_ns, accepted", [(0, True), (-MAX_MEMORY_AGE_NS + 10**9, True),
                                                 (MAX_CLOCK_AHEAD_NS - 10**8, True),
                                                 (-MAX_MEMORY_AGE_NS - 10**9, False),
                                                 (MAX_CLOCK_AHEAD_NS + 10**9, False), (None, False)])
def test_a_send_time_outside_the_hosts_clock_window_is_rejected(offset_ns, accepted):
    # sent_ns = 0 used to be stored as a latency of ~1.8e15 us, enough to move the run's p99.
    intake, cfg = _intake()
    _open(intake, cfg, 0)
    sent_ns = 0 if offset_ns is None else time.time_ns() + offset_ns
    intake.file(_memory(intake, 1, 0, 3, sent_ns), 1)
    rejected, links, latencies = intake.run_totals()
    if accepted:
        assert rejected == {} and links[1]["received"] == 1 and max(latencies) < MAX_MEMORY_AGE_NS // 1000
    else:
        assert rejected == {"bad_timestamp": 1} and links == {} and latencies == []
