"""swarm-train planner on the smoke preset, and the plan-head losses on cases with known answers."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from agents.planner import Planner
from training import cli_train
from training.label_efficiency import LabelEfficiencyRequest, label_efficiency
from training.planner.heads import ScoreUnits, class_weights, plan_losses


@pytest.fixture(scope="module")
def cohort(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("planner") / "cohort"
    label_efficiency(LabelEfficiencyRequest(seeds=1, out=str(root), preset="smoke", progress=False,
                                            stage1_set=("epochs=1",), evaluate=False), lambda line: None)
    return root


def _train(cohort: Path, out: Path, method: str = "cs-jepa", *extra: str) -> int:
    return cli_train.main(["planner", "--preset", "smoke", "--stage1", str(cohort / "runs" / f"{method}-seed0"),
                           "--method", method, "--seed", "0", "--out", str(out), "-q", *extra])


def test_planner_is_made_loaded_and_resumed_to_the_same_weights(cohort, tmp_path, capsys):
    out = tmp_path / "planner"
    assert _train(cohort, out) == 0
    planner = Planner.load(out / "planner.pt")
    assert planner.n_plans == 25 and planner.plans.shape == (25, 16)
    manifest = json.loads((out / "manifest.json").read_text())
    for key in ("command", "seed", "csjepa_swarm", "branches_sha256", "deploy_sha256", "grid", "replan_every"):
        assert key in manifest
    assert manifest["command"].startswith("swarm-train planner --preset smoke")
    metrics = json.loads((out / "test_metrics.json").read_text())
    assert {"overall", "n6", "n8", "n10"} <= set(metrics["test"])
    assert cli_train.main(["describe", str(out / "planner.pt")]) == 0
    described = capsys.readouterr().out
    assert "a planner checkpoint" in described and "25 plans" in described and "swarm-train planner" in described
    first = {k: v.clone() for k, v in planner.state_dict().items()}
    # killed after its first phase: the plan head is trained again, to the same numbers
    (out / "planner.pt").unlink()
    (out / "manifest.json").unlink()
    assert _train(cohort, out) == 0
    again = Planner.load(out / "planner.pt").state_dict()
    assert all(torch.equal(first[k], again[k]) for k in first)
    before = (out / "planner.pt").read_bytes()
    assert _train(cohort, out) == 0 and (out / "planner.pt").read_bytes() == before  # finished: a no-op


def test_bad_inputs_are_one_line_errors(cohort, tmp_path, capsys):
    assert _train(cohort, tmp_path / "a", "cs-jepa", "--set", "head_epochs=0") == 2
    assert "head_epochs must be >= 1" in capsys.readouterr().err
    assert cli_train.main(["planner", "--preset", "smoke", "--stage1", str(cohort / "runs" / "cs-jepa-seed0"),
                           "--method", "future-recon", "--seed", "0", "--out", str(tmp_path / "b")]) == 2
    assert "trained with method 'cs-jepa'" in capsys.readouterr().err
    value_branches = tmp_path / "seq"
    from training.data.branch_config import branch_preset
    from training.data.branch_writer import write_branch_dataset
    write_branch_dataset(branch_preset("smoke"), value_branches)
    assert _train(cohort, tmp_path / "c", "cs-jepa", "--branches", str(value_branches)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "PlanGrid" in err[0]


def test_plan_losses_and_class_weights_on_known_cases():
    scores = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [2.0, 0.0, 0.0]], dtype=torch.float64)
    weights = class_weights(scores)  # best plans: 1, 1, 0 -> frequencies 1/3, 2/3, 0
    assert torch.allclose(weights, torch.tensor([4 / 3, 2 / 3, 0.0], dtype=torch.float64))
    units = ScoreUnits.of(scores)
    exact = plan_losses(scores.clone(), scores, units, weights)
    assert float(exact["regression"]) == 0.0
    worse = plan_losses(scores.flip(1), scores, units, weights)
    assert float(worse["listwise"]) > float(exact["listwise"]) and float(worse["plan"]) > float(exact["plan"])
    # the listwise loss of the true scores is the entropy of their softmax: its minimum over predictions
    p = torch.softmax(scores / units.tau, dim=1)
    assert abs(float(exact["listwise"]) - float(-(p * p.log()).sum(1).mean())) < 1e-9
