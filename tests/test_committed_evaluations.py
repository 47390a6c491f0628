"""Committed sensitivity analyses of the replication are what their configs say: re-derived here
from the committed paper-protocol evaluation (`results/replication/eval/`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

RESULTS = Path(__file__).resolve().parents[1] / "results" / "replication"


def _load(name: str) -> dict:
    return json.loads((RESULTS / name / "results.json").read_text())


@pytest.mark.parametrize("fixed_name, scaled_name", [("eval", "eval_label_variance"),
                                                     ("eval_ridge_alpha_cv", "eval_ridge_alpha_cv_label_variance")])
def test_the_label_variance_evaluation_is_the_fixed_one_divided_by_the_label_variances(fixed_name, scaled_name):
    fixed, scaled = _load(fixed_name), _load(scaled_name)
    assert scaled["config"] == {**fixed["config"], "quantity_scaling": "label_variance"}
    assert scaled["config"]["quantity_scaling"] == "label_variance"
    assert "quantity_scaling = label_variance (paper: fixed)" in scaled["protocol_deviations"]
    for group, values in fixed["label_variance_in_scale_units"].items():  # the data's, whatever the scaling
        assert scaled["label_variance_in_scale_units"][group] == pytest.approx(values, rel=1e-12)
    variance = np.asarray(scaled["label_variance_in_scale_units"]["equal_weighted"])  # [Q]
    scales = np.asarray(scaled["quantity_scales"])
    assert sorted(scaled["per_run"]) == sorted(fixed["per_run"])
    for run_id in fixed["per_run"]:
        for kind in ("z", "h"):
            for metric, divisor in (("acc", variance), ("agr", variance * scales**2)):
                for group in (*fixed["config"]["families"], "equal_weighted"):
                    plain = np.asarray(fixed["per_run"][run_id][kind][metric][group]["per_quantity_auc"])
                    new = scaled["per_run"][run_id][kind][metric][group]
                    # scored from the same cache: equal up to the division's rounding
                    np.testing.assert_allclose(new["per_quantity_auc"], plain / divisor, rtol=1e-9)
                    assert new["auc"] == pytest.approx(np.mean(new["per_quantity_auc"]), rel=1e-12)


def test_the_committed_constant_probe_depends_on_the_data_and_protocol_only():
    """The constant probe reads labels only: the same in every report of the same dataset, draws and
    quantities, whatever the runs, their training length or the ridge alpha; divided by the label
    variances under that scaling; the nine remaining quantities' values without cluster count."""
    base = _load("eval")
    constant = base["constant_probe"]["acc"]
    groups = (*base["config"]["families"], "equal_weighted")
    longer = json.loads((RESULTS.parent / "longer_training" / "eval-5seeds-100ep" / "results.json").read_text())
    for other in (_load("eval_ridge_alpha1000"), longer):
        assert other["dataset_manifest_sha256"] == base["dataset_manifest_sha256"] and other["draws"] == base["draws"]
        for group in groups:
            np.testing.assert_allclose(other["constant_probe"]["acc"][group]["per_quantity_by_budget"],
                                       constant[group]["per_quantity_by_budget"], rtol=1e-12)
    scaled = _load("eval_label_variance")
    variance = np.asarray(scaled["label_variance_in_scale_units"]["equal_weighted"])  # [Q]
    names = base["quantity_names"]
    cut = _load("eval_no_cluster_count")
    kept = [names.index(n) for n in cut["quantity_names"]]
    assert "cluster_count" not in cut["quantity_names"] and len(kept) == 9
    for group in groups:
        plain = np.asarray(constant[group]["per_quantity_auc"])  # [Q]
        np.testing.assert_allclose(scaled["constant_probe"]["acc"][group]["per_quantity_auc"], plain / variance,
                                   rtol=1e-9)
        np.testing.assert_allclose(cut["constant_probe"]["acc"][group]["per_quantity_auc"], plain[kept], rtol=1e-12)
        assert constant[group]["auc"] == pytest.approx(plain.mean(), rel=1e-12)
    # and both methods' probes are scored against it in the table
    assert "| Constant probe (label mean) |" in (RESULTS / "eval" / "table.md").read_text()


def test_the_committed_cross_validated_alphas_come_from_the_grid_and_keep_the_runs_and_draws():
    base, tuned = _load("eval"), _load("eval_ridge_alpha_cv")
    grid = tuned["config"]["ridge_alpha_grid"]
    assert grid and tuned["config"]["cv_folds"] >= 2
    assert any(d.startswith("ridge_alpha_grid = ") for d in tuned["protocol_deviations"])
    assert tuned["draws"] == base["draws"] and tuned["pairs"] == base["pairs"]
    assert {r: v["deploy_sha256"] for r, v in tuned["runs"].items()} == {r: v["deploy_sha256"] for r, v in base["runs"].items()}
    for run_id in base["per_run"]:
        for kind in ("z", "h"):
            chosen = np.asarray(tuned["selected_ridge_alpha"][run_id][kind])  # [K, draws, Q]
            assert chosen.shape == (len(tuned["config"]["budgets"]), len(tuned["draws"]), len(tuned["quantity_names"]))
            assert set(chosen.ravel().tolist()) <= set(grid)
    for group in (*base["config"]["families"], "equal_weighted"):  # the same floor as the paper's probe
        np.testing.assert_allclose(tuned["constant_probe"]["acc"][group]["per_quantity_by_budget"],
                                   base["constant_probe"]["acc"][group]["per_quantity_by_budget"], rtol=1e-12)
