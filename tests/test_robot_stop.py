"""A robot told to stop while its lockstep agent step waits for a memory still finishes (and
publishes) that step: the server says stop right after the last commands, before the robots'
last agent steps, and a run record must not lose them. In-process, no Zenoh: the node's
publishers are stand-ins and the late memory is filed from another thread, as Zenoh would."""

from __future__ import annotations

import json
import threading

import numpy as np

from agents.agent import Agent
from swarm_runtime import codec
from swarm_runtime.config import RunConfig
from swarm_runtime.robot import RobotNode
from test_server_node_inprocess import _Sample  # a Zenoh sample stand-in


class _Publisher:
    def __init__(self):
        self.payloads: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.payloads.append(payload)


def _state(me: int, step: int, neighbors: tuple[int, ...]) -> codec.State:
    obs = np.zeros(codec.OBS_DIM, dtype=np.float32)
    obs[6] = 1.0  # active
    empty = np.zeros((0, 2), dtype=np.float32)
    return codec.State(me, 0, step, obs, neighbors, np.zeros((len(neighbors), 2), dtype=np.float32),
                       np.zeros((len(neighbors), 2), dtype=np.float32), empty, neighbors, True)


def test_stop_during_a_lockstep_wait_is_handled_after_the_step(tmp_path):
    cfg = RunConfig(robots=2, faults="clean", steps=2, run_id="stop-test", step_deadline_s=5.0)
    node = RobotNode(0, cfg, port=0, agent=Agent(seed=0), out_dir=tmp_path)
    node.pub_mem, node.pub_pred = _Publisher(), _Publisher()
    node._start_episode(0)
    node.intake.inbox.subscribed_after[1] = -1
    # The stop is queued first; robot 1's memory of step 0 (which step 1 waits for) comes later.
    node._on_control(_Sample("control", json.dumps({"kind": "stop", "run": cfg.run_id}).encode()))
    memory = codec.encode_memory(node.rh, 1, 0, 0, 0, np.ones(64, dtype=np.float32))
    timer = threading.Timer(0.3, node._on_mem, args=(1, _Sample("mem", memory)))
    timer.start()
    try:
        node._think(_state(0, 1, (1,)))  # must not leave on the stop before its step is done
    finally:
        timer.join()
    assert node.wait_timeouts == 0 and node.model_steps == 1
    pred = codec.decode_prediction(node.pub_pred.payloads[-1], node.rh, cfg.robots)
    assert pred.step == 1 and list(pred.used) == [1]  # the late memory entered the mean
    kinds = []
    while not node.events.empty():
        kinds.append(node.events.get()[0])
    assert "control" in kinds  # the stop is still there, for the main loop to act on
