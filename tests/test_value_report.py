"""training.value.study and training.value.report: paired seed statistics with known answers, and
the report's files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from training.value.report import PAPER_TABLE_IV, REPORT_FILES, table_markdown, write_value_report
from training.value.study import value_study

SCOPE_NAMES = ("overall", "n8", "n16", "n32")
N_RESAMPLES = 2_000  # the interval's resample count does not change what these tests check


def _endpoints(n_seeds=8, cs_worse_seeds=()):
    """CS-JEPA has lower MSE and regret and higher Pearson in every seed but ``cs_worse_seeds``."""
    rng = np.random.default_rng(0)
    out = {}
    for seed in range(n_seeds):
        sign = -1.0 if seed in cs_worse_seeds else 1.0
        per_scope_fr = {s: {"mse": 0.03 + 0.001 * k + 0.001 * rng.random(), "pearson": 0.7 + 0.01 * rng.random(),
                            "regret": 0.02 + 0.001 * rng.random(), "rows": 100, "groups": 4, "pearson_undefined": 0}
                        for k, s in enumerate(SCOPE_NAMES)}
        per_scope_cs = {s: {**m, "mse": m["mse"] - sign * (0.01 + 0.001 * seed),
                            "pearson": m["pearson"] + sign * 0.1, "regret": m["regret"] - sign * 0.005}
                        for s, m in per_scope_fr.items()}
        out[seed] = {"cs-jepa": per_scope_cs, "future-recon": per_scope_fr}
    return out


def test_cs_better_in_every_seed():
    endpoints = _endpoints()
    endpoints[99] = {"cs-jepa": endpoints[0]["cs-jepa"]}  # one method only: left out
    study = value_study(endpoints, n_resamples=N_RESAMPLES)
    assert study["seeds"] == list(range(8))
    assert list(study["scopes"]) == list(SCOPE_NAMES)
    for scope in SCOPE_NAMES:
        block = study["scopes"][scope]
        cs = np.array([endpoints[s]["cs-jepa"][scope]["mse"] for s in range(8)])
        fr = np.array([endpoints[s]["future-recon"][scope]["mse"] for s in range(8)])
        assert block["mse"]["per_seed"]["cs-jepa"] == pytest.approx(cs.tolist())
        assert block["mse"]["reduction"] == pytest.approx(1 - cs.mean() / fr.mean())
        assert block["mse"]["effect"]["mean"] == pytest.approx(0.01 + 0.001 * 3.5)
        assert block["pearson"]["effect"]["mean"] == pytest.approx(0.1)  # cs - fr: positive favours CS-JEPA
        assert block["regret"]["effect"]["mean"] == pytest.approx(0.005)
        for metric in ("mse", "pearson", "regret"):
            effect = block[metric]["effect"]
            assert effect["p_value"] == 2 / 256 == 0.0078125
            assert (effect["n_favourable"], effect["n_seeds"]) == (8, 8)
            assert effect["ci_low"] <= effect["mean"] <= effect["ci_high"]
        assert block["counts"]["cs-jepa"]["groups"] == [4] * 8
    json.dumps(study, allow_nan=False)  # JSON-ready


def test_mixed_seeds_string_keys_and_too_few_seeds():
    endpoints = {str(k): v for k, v in _endpoints(n_seeds=10, cs_worse_seeds=(1, 4, 9)).items()}
    study = value_study(endpoints, n_resamples=N_RESAMPLES)
    assert study["seeds"] == list(range(10))  # numeric order, not "10" < "2"
    effect = study["scopes"]["overall"]["pearson"]["effect"]
    assert (effect["n_favourable"], effect["n_seeds"]) == (7, 10)
    assert effect["mean"] == pytest.approx(0.1 * (7 - 3) / 10)
    assert 0.0078125 < effect["p_value"] < 1.0
    with pytest.raises(ValueError, match="at least 2 seeds"):
        value_study({0: _endpoints(1)[0], 1: {"cs-jepa": _endpoints(1)[0]["cs-jepa"]}})
    broken = _endpoints(3)
    broken[2]["cs-jepa"]["overall"]["pearson"] = None
    with pytest.raises(ValueError, match="no finite pearson"):
        value_study(broken, n_resamples=N_RESAMPLES)


def test_paper_table_iv():
    assert set(PAPER_TABLE_IV) == set(SCOPE_NAMES)
    for row in PAPER_TABLE_IV.values():
        assert row["reduction"] == pytest.approx(1 - row["cs_mse"] / row["fr_mse"], abs=1e-3)  # rounded MSEs
        assert (row["n_favourable"], row["n_seeds"], row["p_value"]) == (8, 8, 0.0078125)
    assert PAPER_TABLE_IV["overall"]["reduction"] == 0.4546


def test_report_files_and_table(tmp_path):
    study = value_study(_endpoints(), n_resamples=N_RESAMPLES)
    meta = {"commands": ["python -m x"], "commit": "abc123", "date": "2026-01-01T00:00:00Z", "host": "box"}
    paths = write_value_report(study, tmp_path / "out", meta)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(REPORT_FILES)
    assert set(paths) == set(REPORT_FILES)
    results = json.loads(paths["results.json"].read_text())
    assert results["meta"] == meta and results["scopes"].keys() == study["scopes"].keys()
    assert paths["value.png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = paths["table.md"].read_text()
    assert table == table_markdown(study)
    lines = table.splitlines()
    for label in ("Overall", "N=8", "N=16", "Unseen N=32"):
        assert sum(line.startswith(f"| {label} |") for line in lines) == 1 + 3  # Table IV row + 3 endpoints
    for paper in (".01553", ".02847", "45.46%", "+.12907", ".04286", "53.07%", "19.77%", "+.13044", "0.0078125"):
        assert paper in table
    assert "Selected-plan regret" in table
    assert "| Scope | CS-JEPA MSE | Future-Recon MSE | Reduction | Within-context Pearson Δ |" in table


def test_table_scope_outside_the_paper():
    endpoints = _endpoints(3)
    for per_method in endpoints.values():
        for per_scope in per_method.values():
            per_scope["n4"] = dict(per_scope["n8"])
    table = table_markdown(value_study(endpoints, n_resamples=N_RESAMPLES))
    row = next(line for line in table.splitlines() if line.startswith("| n4 |"))
    assert "(" not in row  # no paper value to show beside ours
