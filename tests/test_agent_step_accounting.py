"""Every model-step state a robot takes ends in an agent step or a counted skip: a robot stopped
while its agent steps lag behind its commands reports the states left over (``unfinished_steps``),
and the summary checks states against model steps + skips and says so when they differ
(in-process)."""

from __future__ import annotations

import json

import numpy as np

from agents.agent import Agent
from physics_server.observation import ACTIVE_CHANNEL
from swarm_runtime import codec
from swarm_runtime.config import FaultConfig, RunConfig
from swarm_runtime.robot import RobotNode
from swarm_runtime.robot_events import ThinkLater
from swarm_runtime.wire_spec import WireSpec
from test_robot_stop import _Publisher  # a publisher that keeps what it is given

WIRE = WireSpec.default()


def _state_payload(node: RobotNode, step: int) -> bytes:
    obs = np.zeros(WIRE.obs_width, dtype=np.float32)
    obs[ACTIVE_CHANNEL] = 1.0
    empty = np.zeros((0, 2), dtype=np.float32)
    return codec.encode_state(node.rh, node.me, 0, step, obs, [], empty, empty, empty, [], False, spec=WIRE)


def test_a_robot_stopped_with_agent_steps_set_aside_reports_them_unfinished(tmp_path):
    cfg = RunConfig(robots=2, faults="clean", fault=FaultConfig.preset("clean"), steps=6, run_id="lag")
    node = RobotNode(0, cfg, port=0, agent=Agent(seed=0), out_dir=tmp_path)
    node.pub_mem, node.pub_pred, node.pub_cmd = _Publisher(), _Publisher(), _Publisher()
    node._subscribe = lambda listen, step: None  # no Zenoh session here
    for step in (-1, 0, 1):
        node._take_state(node._decode_state(_state_payload(node, step)))
    for step in (2, 3):  # commanded while a lockstep wait ran; their agent steps were set aside
        st = node._decode_state(_state_payload(node, step))
        node._act(st)
        node.backlog.append(ThinkLater(st))
    node._write_stats()  # stopped before the backlog was worked off
    stats = json.loads((tmp_path / "robots" / "0.json").read_text())
    assert (stats["states"], stats["pre_episode_states"], stats["model_steps"], stats["skipped"]) == (5, 1, 2, 0)
    assert stats["unfinished_steps"] == 2 and len(node.pub_cmd.payloads) == 5


def _record(tmp_path, robots: dict[int, dict]):
    from test_run_summary import _record as hand_built_record

    return hand_built_record(tmp_path, robots=robots)


def test_the_summary_says_when_states_taken_did_not_end_in_model_steps_or_skips(tmp_path):
    from test_record_robustness import ROBOTS, STEPS

    from swarm_runtime.record import load_record
    from swarm_runtime.stats import format_summary, summarize

    full = {"states": STEPS + 1, "pre_episode_states": 1, "model_steps": STEPS - 1, "skipped": 1}
    lagging = dict(full, model_steps=STEPS - 4)
    s = summarize(load_record(_record(tmp_path, {i: lagging if i == 1 else full for i in range(ROBOTS)})))
    assert s["agent_steps"] == {"states": ROBOTS * STEPS, "model_steps": ROBOTS * (STEPS - 1) - 3,
                                "skipped": ROBOTS, "unfinished": 3, "unfinished_by_robot": {"1": 3}}
    assert s["repeatable"] is False
    assert f"3 of {ROBOTS * STEPS} states taken ended in neither a model step nor a counted skip" in format_summary(s)


def test_a_complete_run_passes_the_check_silently(tmp_path):
    from test_record_robustness import ROBOTS, STEPS

    from swarm_runtime.record import load_record
    from swarm_runtime.stats import format_summary, summarize

    full = {"states": STEPS + 1, "pre_episode_states": 1, "model_steps": STEPS, "skipped": 0}
    s = summarize(load_record(_record(tmp_path, {i: full for i in range(ROBOTS)})))
    assert s["agent_steps"]["unfinished"] == 0 and s["repeatable"] is True
    assert "agent steps" not in format_summary(s)
