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


def test_the_label_variance_evaluation_is_the_fixed_one_divided_by_the_label_variances():
    fixed, scaled = _load("eval"), _load("eval_label_variance")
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
                    # the two were scored on different hosts: equal up to float32 rounding
                    np.testing.assert_allclose(new["per_quantity_auc"], plain / divisor, rtol=1e-4)
                    assert new["auc"] == pytest.approx(np.mean(new["per_quantity_auc"]), rel=1e-12)
