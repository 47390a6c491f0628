"""Authentic but replayed or reordered messages are refused and counted as ``replayed`` without
moving any statistic: memories at a robot's intake (before the fault model, which delays and
reorders genuine arrivals itself), and a second prediction of a robot's step in the record; a
memory of a step its sender skips is refused (``skipped_step``) and never pushes the sender's
real newest memory out (in-process)."""

from __future__ import annotations

import json
import time

import msgpack
import numpy as np

from swarm_runtime import codec
from swarm_runtime.config import FaultConfig, RunConfig
from swarm_runtime.faults import FaultModel
from swarm_runtime.memory_intake import MemoryIntake
from swarm_runtime.wire_spec import WireSpec

WIRE = WireSpec.default()


def _intake(faults: str = "clean", steps: int = 20, robots: int = 3) -> tuple[MemoryIntake, RunConfig]:
    cfg = RunConfig(robots=robots, faults=faults, fault=FaultConfig.preset(faults), steps=steps, episodes=2,
                    run_id="replay")
    return MemoryIntake(0, cfg), cfg


def _open(intake: MemoryIntake, cfg: RunConfig, episode: int) -> FaultModel:
    faults = FaultModel(cfg.fault, cfg.seed, episode, cfg.steps, cfg.ticks_per_step)
    intake.start_episode(episode, faults, range(1, cfg.robots))
    return faults


def _memory(intake: MemoryIntake, sender: int, episode: int, step: int, value: float = 1.0) -> bytes:
    return codec.encode_memory(intake.rh, sender, episode, step, time.time_ns(),
                               np.full(WIRE.memory_width, value, np.float32), spec=WIRE)


def test_a_replayed_or_reordered_memory_is_refused_and_moves_no_counter():
    intake, cfg = _intake()
    _open(intake, cfg, 0)
    genuine = [_memory(intake, 1, 0, s) for s in range(4)]
    for payload in genuine:
        intake.file(payload, 1)
    before = intake.inbox.stats[1].__dict__.copy(), len(intake.inbox.latencies_us)
    for payload in genuine + genuine[::-1]:  # the same again, then in reverse order
        intake.file(payload, 1)
    assert intake.rejected == {"replayed": 8}
    assert (intake.inbox.stats[1].__dict__, len(intake.inbox.latencies_us)) == before
    intake.file(_memory(intake, 1, 0, 4), 1)  # the sender's next real memory is still taken
    rejected, links, latencies = intake.run_totals()
    assert rejected == {"replayed": 8} and links[1]["received"] == 5 and len(latencies) == 5


def test_a_replay_of_the_episode_before_is_refused_too():
    intake, cfg = _intake()
    _open(intake, cfg, 0)
    last = _memory(intake, 1, 0, cfg.steps - 1)
    intake.file(last, 1)
    _open(intake, cfg, 1)
    intake.file(_memory(intake, 1, 1, 0), 1)
    intake.file(last, 1)
    rejected, links, _ = intake.run_totals()
    assert rejected == {"replayed": 1} and links[1]["received"] == 2


def test_genuine_memories_under_the_combined_faults_are_all_taken():
    # The fault model delays, drops and reorders at the receiver; the replay check sees the
    # arrivals in their send order and must refuse none of them.
    intake, cfg = _intake("combined", steps=60, robots=4)
    faults = _open(intake, cfg, 0)
    sent = 0
    for step in range(cfg.steps):
        intake.current_step = step
        for j in (1, 2, 3):
            if not faults.skips(j, step):
                intake.file(_memory(intake, j, 0, step), j)
                sent += 1
        intake.neighbor_mean([1, 2, 3], {0, 1, 2, 3}, step)
        assert not intake.inbox.missing([1, 2, 3], {0, 1, 2, 3}, step)
    rejected, links, _ = intake.run_totals()
    assert rejected == {} and sum(v["received"] for v in links.values()) == sent
    assert sum(v["dropped"] for v in links.values()) > 0  # the faults were on


def test_a_memory_of_a_skipped_step_is_refused_and_keeps_the_genuine_one():
    # It used to enter the neighbour mean and push the sender's real newest memory out of the
    # inbox, so the next lockstep step waited its whole deadline for a memory already taken.
    intake, cfg = _intake("combined", steps=60, robots=2)
    faults = _open(intake, cfg, 0)
    skipped = next(s for s in range(1, cfg.steps - 2) if faults.skips(1, s) and not faults.skips(1, s - 1)
                   and faults.delivered(1, 0, s - 1))
    intake.current_step = skipped
    intake.file(_memory(intake, 1, 0, skipped - 1, value=1.0), 1)
    intake.file(_memory(intake, 1, 0, skipped, value=9.0), 1)  # forged: robot 1 sends nothing at this step
    assert intake.rejected == {"skipped_step": 1}
    at = max(skipped, faults.release(1, 0, skipped - 1))
    mean, used = intake.neighbor_mean([1], {0, 1}, at)
    assert used == [1] and mean.max() == 1.0
    assert not intake.still_missing([1], {0, 1}, at)


def _record(tmp_path, preds) -> "object":
    from swarm_runtime.record import load_record

    cfg = RunConfig(robots=2, faults="clean", fault=FaultConfig.preset("clean"), episodes=1, steps=3,
                    run_id="replay-record")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    rh = codec.run_hash(cfg.run_id)
    with open(run_dir / "predictions.msgpack", "wb") as fh:
        for sender, step, z in preds:
            payload = codec.encode_prediction(rh, sender, 0, step, np.full(WIRE.z_shape, z, np.float32),
                                              np.ones(WIRE.obs_width, np.float32), [], [],
                                              np.zeros(WIRE.memory_width, np.float32), spec=WIRE)
            fh.write(msgpack.packb([sender, payload], use_bin_type=True))
    return load_record(run_dir)


def test_a_second_prediction_of_the_same_robot_step_is_refused_and_counted(tmp_path):
    from swarm_runtime.stats import summarize

    rec = _record(tmp_path, [(0, 0, 1.0), (1, 0, 1.0), (0, 1, 1.0), (0, 0, 7.0), (0, 1, 7.0)])
    assert rec.pred_rejected == 2 and rec.pred_replayed == 2
    assert rec.predicted[0].sum() == 3 and np.nanmax(rec.z_hat) == 1.0  # the first (genuine) one stays
    messages = summarize(rec)["messages"]
    assert messages["predictions_rejected"] == 2 and messages["predictions_replayed"] == 2
