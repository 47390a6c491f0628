"""Parity of receiver-local planning: lockstep, clean faults, N = 4 — the plans the robot
processes chose (and their scores) equal those of the batched planner (``Planner.choose``, batch
[1, N]) on the memories recomputed in-process from the recorded observations and neighbour means.
And a run with each controller completes under --faults combined at N = 8."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.planner import Planner
from planner_support import write_planner
from swarm_runtime.record import load_record
from test_runtime_support import swarm  # noqa: F401  (fixture)

STEPS, REPLAN = 14, 4


def test_robot_processes_choose_the_plans_of_the_batched_planner(swarm, tmp_path):
    folder = write_planner(tmp_path / "planner", seed=1)
    run = swarm("planner-parity", "--robots", "4", "--graph", "ring", "--faults", "clean", "--steps", str(STEPS),
                "--seed", "5", "--controller", "cs-jepa", "--agent", str(folder))
    rc, out, err = run.finish()
    assert rc == 0, out + err[-3000:]
    rec = load_record(run.out)
    assert rec.predicted.all() and rec.plans_rejected == 0
    planner = Planner.load(run.out / "planner.pt")
    obs = torch.from_numpy(rec.pred_obs[0]).unsqueeze(0)  # [1, T, N, 10]
    used = torch.from_numpy(rec.pred_used[0]).to(torch.float32)  # [T, N, N]
    h = torch.zeros(1, 4, planner.agent.cfg.memory)  # [1, N, 64]
    replans = [t for t in range(STEPS) if t % REPLAN == 0]
    with torch.no_grad():
        for t in range(STEPS):
            # the mean of the memories robot i used at step t: its neighbours' h of step t - 1
            nbar = (used[t] @ h[0] / used[t].sum(-1, keepdim=True).clamp(min=1)).unsqueeze(0)  # [1, N, 64]
            h = planner.step(obs[:, t], nbar, h)  # [1, N, 64]
            np.testing.assert_allclose(rec.pred_h[0, t], h[0].numpy(), atol=1e-5, rtol=0)
            chosen = rec.plan_index[0, t]  # [N]
            if t not in replans:
                assert (chosen == -1).all()
                continue
            index, scores = planner.choose(h)  # [1, N], [1, N, P]
            np.testing.assert_allclose(rec.plan_scores[0, t], scores[0].numpy(), atol=1e-5, rtol=0)
            top2 = np.sort(scores[0].numpy(), axis=-1)[:, -2:]  # [N, 2]
            clear = top2[:, 1] - top2[:, 0] > 1e-4  # a near tie may fall either way in float32
            np.testing.assert_array_equal(chosen[clear], index[0].numpy()[clear])
    assert (rec.plan_index[0, replans] >= 0).all()
    summary = run.summary()
    assert summary["decision_agreement"]["replans_counted"] == len(replans)


@pytest.mark.parametrize("controller", ["nominal", "cs-jepa", "future-recon"])
def test_every_controller_completes_under_combined_faults(swarm, tmp_path, controller):
    extra = [] if controller == "nominal" else ["--agent", str(write_planner(tmp_path / "planner", seed=1))]
    run = swarm(f"faults-{controller}", "--robots", "8", "--faults", "combined", "--steps", "12",
                "--controller", controller, *extra)
    rc, out, err = run.finish()
    assert rc == 0, out + err[-3000:]
    summary = run.summary()
    assert summary["controller"] == controller and summary["episodes_completed"] == 1
    agreement = summary["decision_agreement"]
    if controller == "nominal":
        assert agreement is None
    else:
        assert agreement["decisions"] > 0 and "plans over every episode" in out


def _refused(capsys, argv) -> str:
    from swarm_runtime.run_cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_a_missing_corrupt_or_wrong_planner_is_one_line_before_anything_starts(tmp_path, capsys, monkeypatch):
    from agents.agent import Agent
    from agents.config import AgentConfig
    from swarm_runtime import planner_models

    out = tmp_path / "run"
    base = ["--robots", "5", "--steps", "4", "--out", str(out)]
    monkeypatch.setattr(planner_models, "shipped_planner_path", lambda method: tmp_path / "models" / method / "planner.pt")
    err = _refused(capsys, [*base, "--controller", "cs-jepa"])
    assert "no trained cs-jepa planner ships" in err and "swarm-train planner" in err
    shipped = write_planner(tmp_path / "models" / "future-recon", seed=3)
    assert planner_models.planner_path("future-recon", None) == shipped / "planner.pt"
    err = _refused(capsys, [*base, "--controller", "cs-jepa", "--agent", str(tmp_path)])
    assert "holds no planner.pt" in err and "--out DIR" in err
    Agent(AgentConfig(), seed=0).export(tmp_path / "deploy.pt", {})
    err = _refused(capsys, [*base, "--controller", "cs-jepa", "--agent", str(tmp_path / "deploy.pt")])
    assert "deploy checkpoint" in err and "swarm-train planner" in err
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "planner.pt").write_bytes(b"not a checkpoint")
    assert "swarm-run: error:" in _refused(capsys, [*base, "--controller", "future-recon", "--agent",
                                                    str(tmp_path / "bad")])
    assert not out.exists()  # nothing was written, no process started
