"""Regressions of three measurement/reporting defects an audit of the evaluation found.

Each test encodes the correct behaviour (an independent reference, written from the paper or from
the tool's documented contract); each failed on the audited code:

1. ``swarm-eval``'s score cache was keyed without the fixed physical scales s_d, so after a scale
   change a rerun into the same ``--out`` reported the new scales next to E_acc values computed
   with the old ones (here 4x too large).
2. Beyond 20 outer seeds the sign-flip p-value was a Monte-Carlo estimate (floored near 2e-5),
   although the paper (and ``table.md``) call it the exact paired sign-flip test.
3. ``table.md``'s column headers said "95% CI" whatever ``confidence`` the intervals were made with.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from training.eval.statistics import sign_flip_p_value


def exact_sign_flip_mitm(deltas: np.ndarray) -> float:
    """Exact two-sided sign-flip p by meet-in-the-middle: all 2^n patterns, 2 x 2^(n/2) memory."""
    d = np.asarray(deltas, dtype=np.float64)
    obs = abs(d.sum()) * (1 - 1e-12)

    def all_sums(x):
        s = np.zeros(1)
        for v in x:
            s = np.concatenate([s + v, s - v])
        return s

    half = len(d) // 2
    a, b = np.sort(all_sums(d[:half])), all_sums(d[half:])
    upper = (len(a) - np.searchsorted(a, obs - b, side="left")).sum()  # a + b >= obs
    lower = np.searchsorted(a, -obs - b, side="right").sum()  # a + b <= -obs
    return float(upper + lower) / 2 ** len(d)


def test_reference_agrees_with_the_code_where_the_code_is_exact():
    d = np.random.default_rng(0).normal(0.2, 1.0, 14)
    assert sign_flip_p_value(d) == pytest.approx(exact_sign_flip_mitm(d))


@pytest.mark.parametrize("n", [21, 24])
def test_sign_flip_p_is_exact_beyond_20_seeds(n):
    all_positive = np.linspace(0.1, 1.0, n)
    assert sign_flip_p_value(all_positive) == pytest.approx(2 / 2 ** n, rel=1e-9)  # audited code: 2.0e-05
    mixed = np.random.default_rng(3).normal(0.25, 1.0, n)
    assert sign_flip_p_value(mixed) == pytest.approx(exact_sign_flip_mitm(mixed), rel=1e-9)


def test_table_ci_headers_follow_the_configured_confidence():
    from training.eval.cohort import ScoredRun, summarise_runs
    from training.eval.pipeline import EvalConfig, RunScores
    from training.eval.reports import markdown_report

    cfg = EvalConfig(families=("id_test",), confidence=0.8, n_bootstrap=500)
    rng = np.random.default_rng(0)
    runs = []
    for seed in range(4):
        for method in ("cs-jepa", "future-recon"):
            scores = RunScores(tasks={"id_test": ["flocking", "coverage"]},
                               acc={"id_test": rng.random((2, 2, 3, 5, 10))},
                               agr={"id_test": rng.random((2, 2, 3, 5, 10))})
            runs.append(ScoredRun(f"{method}-{seed}", method, seed, scores))
    results = {"config": cfg.to_dict(), "protocol_deviations": cfg.protocol_deviations(),
               "dataset_manifest_sha256": "0" * 64, **summarise_runs(runs, cfg)}
    text = markdown_report(results)
    assert "80% CI" in text and "95% CI" not in text


def test_cached_scores_are_not_reused_after_a_change_of_the_fixed_scales(tmp_path, monkeypatch):
    import training.eval.evaluate_runs as evaluate_module
    from agents import Agent
    from training import cli_data, cli_eval
    from training.data import open_dataset

    data = tmp_path / "data"
    assert cli_data.main(["--preset", "smoke", "--out", str(data), "--no-progress"]) == 0
    manifest = open_dataset(data).manifest_sha256
    runs = []
    for name in ("cs-jepa-seed0", "future-recon-seed0"):
        method, seed = name.rsplit("-seed", 1)
        run = tmp_path / "runs" / name
        run.mkdir(parents=True)
        Agent(seed=int(seed)).export(run / "deploy.pt", {"method": method, "seed": int(seed)})
        (run / "config.json").write_text(json.dumps({"config": {"method": method, "seed": int(seed)},
                                                     "dataset_manifest_sha256": manifest,
                                                     "stage0_sha256": "a" * 64}))
        runs.append(str(run))

    def evaluate(out: Path) -> dict:
        argv = ["--data", str(data), "--runs", *runs, "--out", str(out), "--preset", "smoke",
                "--no-progress", "--set", "families=id_test"]
        assert cli_eval.main(argv) == 0
        return json.loads((out / "results.json").read_text())

    def e_acc(results: dict) -> float:
        return results["per_run"]["cs-jepa-seed0"]["z"]["acc"]["equal_weighted"]["auc"]

    before = evaluate(tmp_path / "eval")
    world_scales = evaluate_module.fixed_scales
    monkeypatch.setattr(evaluate_module, "fixed_scales", lambda config: world_scales(config) * 2.0)
    rerun = evaluate(tmp_path / "eval")  # same --out: the cache is consulted
    fresh = evaluate(tmp_path / "eval_fresh")  # no cache
    assert fresh["quantity_scales"] == rerun["quantity_scales"] == [2 * s for s in before["quantity_scales"]]
    assert e_acc(fresh) == pytest.approx(e_acc(before) / 4)  # E_acc scales as 1 / s^2
    assert e_acc(rerun) == pytest.approx(e_acc(fresh))  # audited code: the stale value, 4x too large
