"""The end of a lockstep run is repeatable: the server says stop right after the last commands,
before the robots' last agent steps, so a robot told to stop (or seeing a neighbour leave on that
stop) while its agent step waits for a memory still finishes and publishes that step the same way
whatever the timing. In-process, no Zenoh: the node's publishers are stand-ins and late memories
are filed from another thread, as Zenoh would."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from agents.agent import Agent
from physics_server.observation import ACTIVE_CHANNEL
from swarm_runtime import codec
from swarm_runtime.bus import Keys
from swarm_runtime.config import RunConfig
from swarm_runtime.robot import RobotNode, _Stop
from swarm_runtime.robot_events import ControlReceived, StateReceived
from swarm_runtime.wire_spec import WireSpec
from test_server_node_inprocess import _Sample  # a Zenoh sample stand-in

WIRE = WireSpec.default()


class _Publisher:
    def __init__(self):
        self.payloads: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.payloads.append(payload)


def _state(me: int, step: int, neighbors: tuple[int, ...]) -> codec.State:
    obs = np.zeros(WIRE.obs_width, dtype=np.float32)
    obs[ACTIVE_CHANNEL] = 1.0  # active
    empty = np.zeros((0, 2), dtype=np.float32)
    return codec.State(me, 0, step, obs, neighbors, np.zeros((len(neighbors), 2), dtype=np.float32),
                       np.zeros((len(neighbors), 2), dtype=np.float32), empty, neighbors, True)


def _node(tmp_path, robots: int, steps: int, run_id: str) -> RobotNode:
    """Robot 0 in episode 0, subscribed to every other robot, with stand-in publishers."""
    cfg = RunConfig(robots=robots, faults="clean", steps=steps, run_id=run_id, step_deadline_s=5.0)
    node = RobotNode(0, cfg, port=0, agent=Agent(seed=0), out_dir=tmp_path)
    node.pub_mem, node.pub_pred, node.pub_cmd = _Publisher(), _Publisher(), _Publisher()
    node._start_episode(0)
    others = tuple(range(1, robots))
    node._listened = others  # as if the pre-episode round had subscribed to them
    for j in others:
        node.intake.inbox.subscribed_after[j] = -1
    return node


def _memory(node: RobotNode, sender: int, step: int) -> _Sample:
    return _Sample("mem", codec.encode_memory(node.rh, sender, 0, step, time.time_ns(),
                                              np.full(64, sender, dtype=np.float32), spec=WIRE))


def _stop(node: RobotNode) -> _Sample:
    return _Sample("control", json.dumps({"kind": "stop", "run": node.cfg.run_id}).encode())


def test_stop_during_a_lockstep_wait_is_handled_after_the_step(tmp_path):
    node = _node(tmp_path, robots=2, steps=2, run_id="stop-test")
    # The stop is queued first; robot 1's memory of step 0 (which step 1 waits for) comes later.
    node._on_control(_stop(node))
    timer = threading.Timer(0.3, node._on_mem, args=(1, _memory(node, 1, 0)))
    timer.start()
    try:
        node._think(_state(0, 1, (1,)))  # must not leave on the stop before its step is done
    finally:
        timer.join()
    assert node.wait_timeouts == 0 and node.model_steps == 1
    pred = codec.decode_prediction(node.pub_pred.payloads[-1], node.rh, node.cfg.robots, spec=WIRE)
    assert pred.step == 1 and list(pred.used) == [1]  # the late memory entered the mean
    assert [type(event) for event in node.backlog] == [ControlReceived]  # kept for the main loop to act on


@pytest.mark.parametrize("last_step", [True, False])
def test_a_neighbour_leaving_after_the_runs_last_state_still_counts_in_the_last_step(tmp_path, last_step):
    # Robot 1 leaves (liveliness DELETE) while robot 0's step 1 waits for robot 2's memory. On the
    # run's last step it left because the server said stop after robot 0's own last command, having
    # sent all it owed: whether that DELETE came first is timing, so it must not change the step.
    # Before the last step a neighbour that leaves has died: it is dropped from the mean.
    node = _node(tmp_path, robots=3, steps=2 if last_step else 3, run_id="leave-test")
    node._on_mem(1, _memory(node, 1, 0))
    node._on_robot_alive(_Sample(Keys(node.cfg.run_id).robot_alive(1), kind="SampleKind.DELETE"))
    timer = threading.Timer(0.3, node._on_mem, args=(2, _memory(node, 2, 0)))
    timer.start()
    try:
        st = _state(0, 1, (1, 2))
        node._act(st)
        node._think(st)
    finally:
        timer.join()
    pred = codec.decode_prediction(node.pub_pred.payloads[-1], node.rh, node.cfg.robots, spec=WIRE)
    assert node.wait_timeouts == 0 and pred.step == 1
    assert list(pred.used) == ([1, 2] if last_step else [2])


def test_steps_set_aside_by_a_wait_run_before_a_stop_that_came_after_them(tmp_path):
    # Step 1 waits for robot 1's memory of step 0; meanwhile the state of step 2 comes (its agent
    # step is set aside) and, just as the wait ends, the server's stop. Step 2 must still be done.
    node = _node(tmp_path, robots=2, steps=3, run_id="order-test")
    stop_waiting = node.intake.stop_waiting

    def stop_arrives_as_the_wait_ends():
        node._on_control(_stop(node))
        stop_waiting()

    node.intake.stop_waiting = stop_arrives_as_the_wait_ends
    st = _state(0, 2, (1,))
    node.events.put(StateReceived(codec.encode_state(node.rh, st.sender, st.episode, st.step, st.obs, st.neighbors,
                                                     st.rel_pos, st.rel_vel, st.avoid_rel_pos, st.listen, st.final,
                                                     spec=WIRE)))
    # Robot 1's memories come in its send order (an older one after a newer is a replay); step 2
    # will use the one of step 1, so it does not wait.
    timer = threading.Timer(0.3, lambda: [node._on_mem(1, _memory(node, 1, s)) for s in (0, 1)])
    timer.start()
    try:
        node._think(_state(0, 1, (1,)))
        with pytest.raises(_Stop):
            node._loop()
    finally:
        timer.join()
    steps = [codec.decode_prediction(p, node.rh, 2, spec=WIRE).step for p in node.pub_pred.payloads]
    assert steps == [1, 2] and node.wait_timeouts == 0


def test_a_robot_resuming_after_a_stall_takes_the_queued_state_before_judging_the_server_silent(tmp_path):
    # SIGSTOP a robot for longer than the silence limit: when it resumes, the server's next state
    # is already in its queue, so it must not leave as if the server had gone.
    node = _node(tmp_path, robots=2, steps=2, run_id="stall")
    node.heard_server, node.last_server = True, 0.0  # silent "for ages"
    empty = np.zeros((0, 2), dtype=np.float32)
    state = codec.encode_state(node.rh, 0, 0, 0, np.ones(WIRE.obs_width, dtype=np.float32), [], empty, empty,
                               empty, [], False, spec=WIRE)
    node.events.put(StateReceived(state))
    node._on_control(_stop(node))
    with pytest.raises(_Stop):
        node._loop()
    assert node.state_intake.taken == 1 and node.model_steps == 1  # the state was taken; the stop ended the loop


@pytest.mark.parametrize("deadline", [0.5, 2.0, 5.0, 30.0])
def test_the_silence_limit_outlasts_every_wait_of_the_server(deadline):
    # The server may be silent for a whole lockstep deadline or pre-episode round while it waits
    # for one slow robot; the others must not take that for a dead server (they all quit before).
    cfg = RunConfig(robots=4, step_deadline_s=deadline)
    assert cfg.server_silence_limit_s >= max(cfg.step_deadline_s, cfg.pre_episode_wait_s) + 2.0
