"""A robot takes only its own states and memories from their senders' own keys (in-process, no
Zenoh): a well-formed message under the wrong key is rejected and counted, never used."""

from __future__ import annotations

import numpy as np

from agents.agent import Agent
from swarm_runtime import codec
from swarm_runtime.config import RunConfig
from swarm_runtime.faults import FaultModel
from swarm_runtime.memory_intake import MemoryIntake
from swarm_runtime.robot import RobotNode


def test_a_memory_published_under_another_robots_key_is_rejected():
    cfg = RunConfig(robots=4, faults="clean", steps=10, run_id="spoof")
    intake = MemoryIntake(0, cfg)
    intake.start_episode(0, FaultModel(cfg.fault, cfg.seed, 0, cfg.steps, cfg.ticks_per_step), [1, 3])
    # robot 3's memory arriving on robot 1's key
    intake.file(codec.encode_memory(intake.rh, 3, 0, 2, 0, np.ones(codec.MEMORY_DIM, dtype=np.float32)), 1)
    assert intake.rejected == {"sender_mismatch": 1}
    assert not intake.inbox.holds(3, 2) and not intake.inbox.holds(1, 2)


def test_a_state_addressed_to_another_robot_is_rejected(tmp_path):
    cfg = RunConfig(robots=2, faults="clean", steps=2, run_id="addressing")
    node = RobotNode(0, cfg, port=0, agent=Agent(seed=0), out_dir=tmp_path)
    empty = np.zeros((0, 2), dtype=np.float32)
    for_robot_1 = codec.encode_state(node.rh, 1, 0, 0, np.ones(codec.OBS_DIM, dtype=np.float32), [],
                                     empty, empty, empty, [], False)
    assert node._decode_state(for_robot_1) is None
    assert node.intake.rejected == {"sender_mismatch": 1} and node.states == 0
