"""A robot takes only its own states and memories from their senders' own keys (in-process, no
Zenoh): a well-formed message under the wrong key, a replayed state or a liveliness token under a
key that merely looks like a robot's is rejected and counted, never used."""

from __future__ import annotations

import numpy as np

import pytest

from agents.agent import Agent
from swarm_runtime import codec
from swarm_runtime.bus import key_index
from swarm_runtime.config import RunConfig
from swarm_runtime.faults import FaultModel
from swarm_runtime.memory_intake import MemoryIntake
from swarm_runtime.robot import RobotNode
from swarm_runtime.robot_events import RobotToken
from swarm_runtime.wire_spec import WireSpec

WIRE = WireSpec.default()


def test_a_memory_published_under_another_robots_key_is_rejected():
    cfg = RunConfig(robots=4, faults="clean", steps=10, run_id="spoof")
    intake = MemoryIntake(0, cfg)
    intake.start_episode(0, FaultModel(cfg.fault, cfg.seed, 0, cfg.steps, cfg.ticks_per_step), [1, 3])
    # robot 3's memory arriving on robot 1's key
    intake.file(codec.encode_memory(intake.rh, 3, 0, 2, 0, np.ones(WIRE.memory_width, dtype=np.float32),
                                    spec=WIRE), 1)
    assert intake.rejected == {"sender_mismatch": 1}
    assert not intake.inbox.holds(3, 2) and not intake.inbox.holds(1, 2)


def test_a_state_addressed_to_another_robot_is_rejected(tmp_path):
    cfg = RunConfig(robots=2, faults="clean", steps=2, run_id="addressing")
    node = RobotNode(0, cfg, port=0, agent=Agent(seed=0), out_dir=tmp_path)
    empty = np.zeros((0, 2), dtype=np.float32)
    for_robot_1 = codec.encode_state(node.rh, 1, 0, 0, np.ones(WIRE.obs_width, dtype=np.float32), [],
                                     empty, empty, empty, [], False, spec=WIRE)
    assert node._decode_state(for_robot_1) is None
    assert node.intake.rejected == {"sender_mismatch": 1} and node.state_intake.taken == 0


def _state_payload(node: RobotNode, episode: int, step: int) -> bytes:
    empty = np.zeros((0, 2), dtype=np.float32)
    return codec.encode_state(node.rh, node.me, episode, step, np.ones(WIRE.obs_width, dtype=np.float32), [],
                              empty, empty, empty, [], False, spec=WIRE)


def test_a_replayed_or_reordered_state_is_rejected_and_does_not_step_the_memory(tmp_path):
    cfg = RunConfig(robots=2, faults="clean", steps=10, episodes=2, run_id="replay")
    node = RobotNode(0, cfg, port=0, agent=Agent(seed=0), out_dir=tmp_path)
    order = [(0, -1), (0, 0), (0, 1), (0, 2), (0, 1), (0, 2), (0, 3), (1, -1), (0, 4), (1, 0)]
    accepted = [node._decode_state(_state_payload(node, e, s)) is not None for e, s in order]
    assert accepted == [True, True, True, True, False, False, True, True, False, True]
    assert node.intake.rejected == {"stale_state": 3} and node.state_intake.taken == 7


@pytest.mark.parametrize("tail, index", [("3", 3), ("0", 0), ("12", 12), ("03", None), ("00", None),
                                         ("\u0663", None), ("\u00b2", None), ("-1", None), ("", None), ("x", None)])
def test_key_index_takes_only_the_canonical_spelling_of_a_robot(tail, index):
    # .../03 or an Arabic-Indic 3 must not alias robot 3 (dropping such a token made it look dead);
    # a superscript two passed isdigit() and then raised inside the Zenoh callback.
    assert key_index(f"run/abc/alive/robot/{tail}") == index


def test_a_liveliness_token_that_is_not_a_robot_of_the_run_is_counted_not_used(tmp_path):
    cfg = RunConfig(robots=3, faults="clean", steps=2, run_id="tokens")
    node = RobotNode(0, cfg, port=0, agent=Agent(seed=0), out_dir=tmp_path)
    node._handle(RobotToken(key_index("run/x/alive/robot/01"), gone=True))
    node._handle(RobotToken(7, gone=True))
    assert node.alive == {0, 1, 2} and node.intake.rejected == {"unknown_robot_token": 2}
    node._handle(RobotToken(key_index("run/x/alive/robot/1"), gone=True))
    assert node.alive == {0, 2}
