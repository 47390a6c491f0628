"""The planning controller without processes: replanning cadence, held gains, skipped steps, the
order of memory and command, the decision file, the summary's agreement figures and the planner
checks `swarm-run` makes before it starts anything."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from physics_server.branches import PlanGrid
from physics_server.observation import ACTIVE_CHANNEL
from planner_support import make_planner, write_planner
from swarm_runtime import codec, robot
from swarm_runtime.config import RunConfig
from swarm_runtime.controllers import DEFAULT_CONTROLLER, PlannedFlocking, law_command
from swarm_runtime.decision_log import load_decisions
from swarm_runtime.decision_stats import decision_agreement, per_step_agreement
from swarm_runtime.faults import FaultModel
from swarm_runtime.planner_models import RunPlanner, load_run_planner, planner_path
from swarm_runtime.wire_spec import WireSpec

WIRE = WireSpec.default()


def _state(rng, step: int, k: int = 3) -> codec.State:
    obs = rng.uniform(-1, 1, WIRE.obs_width).astype(np.float32)
    obs[ACTIVE_CHANNEL] = 1.0
    return codec.State(sender=0, episode=0, step=step, obs=obs, neighbors=tuple(range(1, k + 1)),
                       rel_pos=rng.normal(0, 0.1, (k, 2)).astype(np.float32),
                       rel_vel=rng.normal(0, 0.5, (k, 2)).astype(np.float32),
                       avoid_rel_pos=np.zeros((0, 2), np.float32), listen=(), final=False)


def test_swarm_runs_default_controller_is_the_cs_jepa_planner():
    from swarm_runtime.run_flags import build_parser, config_from_args

    assert DEFAULT_CONTROLLER == "cs-jepa" and config_from_args(build_parser().parse_args([])).controller == "cs-jepa"
    assert RunConfig(robots=4).controller == "nominal"  # a record written before the field flew the law
    RunConfig(robots=4, controller="cs-jepa")
    RunConfig(robots=4, controller="future-recon")


def test_held_plan_flies_its_gains_and_an_episode_starts_nominal():
    grid = PlanGrid()
    ctl = PlannedFlocking(make_planner(3), grid, 4)
    assert [s for s in range(13) if ctl.replans_at(s)] == [0, 4, 8, 12]
    st = _state(np.random.default_rng(0), 0)
    np.testing.assert_array_equal(ctl.command(st), law_command(st, grid.gains(grid.zero_plan)))
    h = torch.randn(1, 1, WIRE.memory_width, generator=torch.Generator().manual_seed(1))
    index, scores = ctl.plan(h)
    with torch.no_grad():
        expected, expected_scores = ctl.planner.choose(h)
    assert index == int(expected[0, 0]) == int(np.argmax(scores)) and scores.shape == (grid.n_plans,)
    np.testing.assert_array_equal(scores, expected_scores[0, 0].numpy())
    np.testing.assert_array_equal(ctl.command(st), law_command(st, grid.gains(index)))
    ctl.start_episode()
    assert ctl.plan_index == grid.zero_plan


class _Recorder:
    def __init__(self, name: str, log: list):
        self.name, self.log = name, log

    def put(self, payload: bytes) -> None:
        self.log.append((self.name, payload))


def _node(tmp_path, skips: set[int]):
    class SkipAt(FaultModel):
        def skips(self, robot_id, step):
            return step in skips

    cfg = RunConfig(robots=4, clock="realtime", faults="clean", controller="cs-jepa", run_id="unit")
    run_planner = RunPlanner(make_planner(5), PlanGrid(), 4, {})
    node = robot.RobotNode(0, cfg, 0, run_planner.planner.agent, tmp_path, run_planner)
    log: list = []
    node.pub_cmd, node.pub_mem, node.pub_pred = (_Recorder(n, log) for n in ("cmd", "mem", "pred"))
    return node, log, SkipAt


def test_robot_replans_every_r_steps_after_its_agent_step_and_keeps_the_plan_when_it_skips(tmp_path, monkeypatch):
    node, log, skip_at = _node(tmp_path, {4, 6})
    monkeypatch.setattr(robot, "FaultModel", skip_at)
    rng = np.random.default_rng(2)
    grid, held, chosen = PlanGrid(), None, {}
    for step in range(11):
        st = _state(rng, step)
        start = len(log)
        h_before = node.h.clone()
        node._take_state(st)
        kinds = [k for k, _ in log[start:]]
        cmd = codec.decode_command(next(p for k, p in log[start:] if k == "cmd"), node.rh, 4)
        if step in (0, 8):  # replanning steps: the memory goes out, then the command of the new plan
            assert kinds == ["mem", "cmd", "pred"], (step, kinds)
            with torch.no_grad():
                index, _ = node.controller.planner.choose(node.h)
            held = chosen[step] = int(index[0, 0])
        elif step in (4, 6):  # skipped (4 is a replanning step): the held plan, no agent step
            assert kinds == ["cmd"] and torch.equal(node.h, h_before)
        else:
            assert kinds == ["cmd", "mem", "pred"], (step, kinds)
        np.testing.assert_array_equal(cmd.acc, law_command(st, grid.gains(held)))
        assert cmd.model_step_fired == (step not in (4, 6))
    node.decisions.close()
    index, scores, rejected = load_decisions(tmp_path, 1, 11, 4)
    assert rejected == 0 and scores.shape == (1, 11, 4, grid.n_plans)
    assert {t: int(index[0, t, 0]) for t in range(11) if index[0, t, 0] >= 0} == chosen
    assert node.controller.timing()["replans"] == 2


def test_decision_agreement_figures():
    idx = np.array([[[3, 3, 3, -1], [-1] * 4, [1, 2, 1, 1], [5, 6, 7, 8]]])  # [E=1, T=4, N=4]
    active = np.ones_like(idx, dtype=bool)
    active[0, 2, 1] = False  # the dissenting robot is inactive: step 2 agrees
    agree, disagree, decisions = per_step_agreement(idx[0], active[0])
    assert agree.tolist() == [True, True, False] and decisions == 3 + 3 + 4
    np.testing.assert_allclose(disagree, [0.0, 0.0, 1.0])
    episodes, overall = decision_agreement(idx, active)
    assert overall["all_agree"] == pytest.approx(2 / 3) and overall["replans_counted"] == 3
    assert episodes[0]["pairwise_disagreement"] == pytest.approx(1 / 3)


def test_planner_checks_name_the_file_and_the_fix(tmp_path):
    good = write_planner(tmp_path / "good")
    assert planner_path("cs-jepa", str(good)) == good / "planner.pt"
    assert planner_path("cs-jepa", str(good / "planner.pt")) == good / "planner.pt"
    run = load_run_planner(good / "planner.pt", WIRE, "cs-jepa")
    assert run.replan_every == 4 and run.grid == PlanGrid()
    with pytest.raises(ValueError, match="holds no planner.pt.*swarm-train planner"):
        planner_path("cs-jepa", str(tmp_path))
    odd = write_planner(tmp_path / "odd", grid=PlanGrid(cohesion_levels=(-1.0, 0.0, 1.0)).to_dict())
    with pytest.raises(ValueError, match="plan grid is not the runtime's 25 plans"):
        load_run_planner(odd / "planner.pt", WIRE, "cs-jepa")
    with pytest.raises(ValueError, match="is a cs-jepa planner, not a future-recon one"):
        load_run_planner(write_planner(tmp_path / "cs", method="cs-jepa") / "planner.pt", WIRE, "future-recon")
    narrow = WireSpec.from_dict({**WIRE.to_dict(), "memory_width": 32})
    with pytest.raises(ValueError, match="widths do not match"):
        load_run_planner(good / "planner.pt", narrow, "cs-jepa")
