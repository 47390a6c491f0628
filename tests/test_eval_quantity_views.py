"""Every evaluation reports three quantity views (fixed, unit, label-variance) of its accuracy AUCs and
paired deltas, with the constant probe and the oracle rows beside the methods (``OUT/oracle/``,
reused while the dataset and config are the same; ``--no-oracle`` skips them)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from training.eval.quantity_views import VIEWS, accuracy_view_weights, label_variance_weights, view_weights

PAIR = ("cs-jepa-seed0", "future-recon-seed0")
FAST = ["--preset", "smoke", "--no-progress", "--set", "families=id_test"]


def test_view_weights_are_one_implementation_for_the_eval_and_the_oracle():
    from training.eval import endpoints, oracle_stats

    scales, variance = np.array([0.5, 2.0, 1.0]), np.array([4.0, 0.25, 0.0])
    weights = {v: view_weights(v, scales, variance) for v in VIEWS}
    np.testing.assert_allclose(weights["fixed"]["acc"], 1.0)
    np.testing.assert_allclose(weights["unit"]["acc"], scales**2)  # (err / s)^2 * s^2 = err^2
    np.testing.assert_allclose(weights["label_variance"]["acc"], [0.25, 4.0, 0.0])  # a flat quantity weighs 0
    np.testing.assert_allclose(weights["label_variance"]["agr"], [1.0, 1.0, 0.0])  # 1 / (v s^2)
    assert {v: w.tolist() for v, w in oracle_stats.view_weights(scales, variance).items()} == \
        {v: w["acc"].tolist() for v, w in weights.items()}
    assert oracle_stats.view_weights is accuracy_view_weights and endpoints.label_variance_weights is label_variance_weights
    with pytest.raises(ValueError, match="no label variance for c"):
        label_variance_weights(variance, scales, ["a", "b", "c"])
    with pytest.raises(ValueError, match="unknown quantity view"):
        view_weights("log", scales, variance)


def test_the_unit_view_is_the_endpoint_with_every_scale_one():
    """A tiny synthetic cohort: the unit view of the fixed-scale scores equals the endpoints computed
    by hand with s_d = 1; the fixed view is the results' own AUC; label variance divides by v_d."""
    from training.eval.cohort import ScoredRun, summarise_runs, summarise_views
    from training.eval.endpoints import budget_auc, episode_endpoints
    from training.eval.pipeline import EvalConfig, RunScores

    rng = np.random.default_rng(0)
    cfg = EvalConfig(budgets=(2, 4), n_draws=2, families=("id_test",), n_bootstrap=200)
    scales = np.array([0.5, 2.0, 3.0])  # [Q]
    w, n, k, d, q = 5, 3, 2, 2, 3
    tasks = ["a", "a", "b"]
    runs, by_hand = [], {}
    for i, (method, seed) in enumerate((("cs-jepa", 0), ("future-recon", 0))):
        labels = rng.normal(size=(3, w, q))  # [E, W, Q]
        decoded = labels[:, :, None, None, None, :] + rng.normal(size=(3, w, n, k, d, q)) * (i + 1)  # [E, W, N, K, D, Q]
        active = np.ones((w, n), dtype=bool)
        fixed = np.stack([episode_endpoints(decoded[e], active, labels[e], scales)[0] for e in range(3)])  # [E, K, D, Q]
        unit = np.stack([episode_endpoints(decoded[e], active, labels[e], np.ones(q))[0] for e in range(3)])
        acc = np.stack([fixed, fixed], axis=1)  # [E, F, K, D, Q]: both kinds alike
        runs.append(ScoredRun(f"{method}-seed{seed}", method, seed,
                              RunScores(tasks={"id_test": tasks}, acc={"id_test": acc}, agr={"id_test": acc * 0})))
        per_task = np.mean([unit[:2].mean(axis=0), unit[2]], axis=0)  # [K, D, Q] task-balanced
        by_hand[runs[-1].run_id] = float(budget_auc(per_task.mean(axis=(1, 2)), cfg.auc_weights))
    variance = np.array([0.5, 2.0, 4.0])
    views = summarise_views(runs, cfg, {v: view_weights(v, scales, variance) for v in VIEWS})
    plain = summarise_runs(runs, cfg)
    for run_id, expected in by_hand.items():
        assert views["unit"]["per_run"][run_id]["z"]["equal_weighted"] == pytest.approx(expected, rel=1e-12)
        assert views["fixed"]["per_run"][run_id]["z"]["id_test"] == pytest.approx(
            plain["per_run"][run_id]["z"]["acc"]["id_test"]["auc"], rel=1e-12)
        lv = np.asarray(plain["per_run"][run_id]["h"]["acc"]["equal_weighted"]["per_quantity_auc"]) / variance
        assert views["label_variance"]["per_run"][run_id]["h"]["equal_weighted"] == pytest.approx(lv.mean(), rel=1e-12)
    effect = views["unit"]["effects"]["z"]["equal_weighted"]
    assert effect["mean"] == pytest.approx(by_hand["future-recon-seed0"] - by_hand["cs-jepa-seed0"], rel=1e-12)
    assert views["fixed"]["effects"]["z"]["id_test"] == plain["effects"]["z"]["acc"]["id_test"]["auc"]


@pytest.fixture(scope="module")
def cohort(smoke_data_dir, smoke_stage0, tmp_path_factory):
    """``(data, runs)``: two stand-in runs (random agents) that record the smoke stage 0 they 'came from'."""
    from agents import Agent
    from training.checkpointing import file_sha256
    from training.data import open_dataset

    _, _, stage0 = smoke_stage0
    manifest_sha = open_dataset(smoke_data_dir).manifest_sha256
    runs = tmp_path_factory.mktemp("views") / "runs"
    for init, name in enumerate(PAIR):  # one seed, two initialisations: deltas that are not zero
        method, seed = name.rsplit("-seed", 1)
        run = runs / name
        run.mkdir(parents=True)
        Agent(seed=init).export(run / "deploy.pt", {"method": method, "seed": int(seed)})
        (run / "config.json").write_text(json.dumps({
            "config": {"method": method, "seed": int(seed)}, "dataset_manifest_sha256": manifest_sha,
            "stage0": str(stage0.checkpoint), "stage0_sha256": file_sha256(stage0.checkpoint)}))
    return smoke_data_dir, [str(runs / n) for n in PAIR]


def _evaluate(data, runs, out: Path, *extra) -> dict:
    from training import cli_eval

    assert cli_eval.main(["--data", str(data), "--runs", *runs, "--out", str(out), *FAST, *extra]) == 0
    return json.loads((out / "results.json").read_text())


def test_results_and_table_carry_three_views_the_constant_and_the_oracle_rows(cohort, tmp_path):
    data, runs = cohort
    results = _evaluate(data, runs, tmp_path / "eval")
    views = results["quantity_views"]
    assert views["primary"] == "fixed" and list(views["views"]) == list(VIEWS)
    assert results["oracle"]["rows"] == ["persistence_t4", "paper_R", "paper_Z", "paper_y_t"]  # no CV rows
    assert results["oracle"]["from_cache"] is False and results["oracle"]["stage0"]["path"]
    assert (tmp_path / "eval" / "oracle" / "oracle.json").is_file()
    scales = np.asarray(results["quantity_scales"])
    for view, entry in views["views"].items():
        assert set(entry["oracle"]) == set(results["oracle"]["rows"])
        for group in ("id_test", "equal_weighted"):
            for kind in ("z", "h"):
                ref, cand = (entry["per_run"][r][kind][group] for r in ("future-recon-seed0", "cs-jepa-seed0"))
                assert entry["effects"][kind][group]["mean"] == pytest.approx(ref - cand, rel=1e-9, abs=1e-15)
        per_quantity = np.asarray(results["constant_probe"]["acc"]["equal_weighted"]["per_quantity_auc"])
        assert entry["constant"]["equal_weighted"] == pytest.approx(
            (per_quantity * np.asarray(entry["acc_weights"])).mean(), rel=1e-9)
    fixed = views["views"]["fixed"]
    assert fixed["per_run"]["cs-jepa-seed0"]["z"]["id_test"] == results["per_run"]["cs-jepa-seed0"]["z"]["acc"]["id_test"]["auc"]
    np.testing.assert_allclose(views["views"]["unit"]["acc_weights"], scales**2)
    oracle = json.loads((tmp_path / "eval" / "oracle" / "oracle.json").read_text())
    assert fixed["oracle"]["paper_R"]["id_test"] == pytest.approx(oracle["scores"]["paper_R"]["id_test"]["fixed"]["auc"])
    table = (tmp_path / "eval" / "table.md").read_text()
    assert "## Quantity views" in table and table.count("| Constant probe (label mean) |") >= 3
    for title in ("fixed scales s_d (the paper's protocol) — primary", "unit scales", "label-variance scaling"):
        assert f"### {title}" in table
    assert "| Oracle: paper probe on true Z(t+4) |" in table and "| Oracle: persistence y(t) vs y(t+4) |" in table


def test_a_cached_oracle_is_reused_and_no_oracle_skips_it(cohort, tmp_path, monkeypatch):
    from training.eval import oracle

    data, runs = cohort
    out = tmp_path / "eval"
    first = _evaluate(data, runs, out)
    stamp = (out / "oracle" / "oracle.json").stat().st_mtime_ns

    def no_recompute(*args, **kwargs):
        raise AssertionError("the cached oracle was recomputed")

    monkeypatch.setattr(oracle, "run_oracle", no_recompute)
    again = _evaluate(data, runs, out)
    assert again["oracle"]["from_cache"] is True and (out / "oracle" / "oracle.json").stat().st_mtime_ns == stamp
    assert again["quantity_views"] == first["quantity_views"]
    skipped = _evaluate(data, runs, tmp_path / "plain", "--no-oracle")
    assert skipped["oracle"]["skipped"] == "--no-oracle" and not (tmp_path / "plain" / "oracle").exists()
    assert all(entry["oracle"] == {} for entry in skipped["quantity_views"]["views"].values())
    table = (tmp_path / "plain" / "table.md").read_text()
    assert "## Quantity views" in table and "| Oracle:" not in table


def test_a_changed_dataset_or_config_recomputes_the_oracle(cohort, smoke_data_dir, tmp_path):
    import dataclasses

    from training import cli_data
    from training.data import open_dataset
    from training.eval.eval_oracle import oracle_report
    from training.eval.evaluate_runs import progress_lines
    from training.eval.pipeline import preset
    from training.eval.runs import read_run

    _, runs = cohort
    records = [read_run(Path(r)) for r in runs]
    cfg = dataclasses.replace(preset("smoke"), families=("id_test",))
    say = progress_lines(False)

    def report(data, config):
        return oracle_report(str(data), tmp_path, config, open_dataset(data).manifest_sha256, records, False, say)

    first, cached, notes = report(smoke_data_dir, cfg)
    assert not cached and not notes and "paper_Z" in first["rows"]
    assert report(smoke_data_dir, cfg)[1] is True
    other = tmp_path / "other_data"
    assert cli_data.main(["--preset", "smoke", "--out", str(other), "--seed", "1", "--no-progress"]) == 0
    changed, cached, _ = report(other, cfg)
    assert not cached and changed["dataset"]["manifest_sha256"] == open_dataset(other).manifest_sha256
    assert report(other, dataclasses.replace(cfg, ridge_alpha=1e-1))[1] is False  # a changed config


def test_a_run_without_its_stage0_on_disk_skips_the_z_row_with_a_note(cohort, tmp_path):
    data, runs = cohort
    moved = []
    for run in runs:
        target = tmp_path / "runs" / Path(run).name
        target.mkdir(parents=True)
        record = json.loads((Path(run) / "config.json").read_text())
        record["stage0"] = str(tmp_path / "gone" / "stage0.pt")
        (target / "config.json").write_text(json.dumps(record))
        (target / "deploy.pt").write_bytes((Path(run) / "deploy.pt").read_bytes())
        moved.append(str(target))
    results = _evaluate(data, moved, tmp_path / "eval")
    assert "paper_Z" not in results["oracle"]["rows"] and "paper_R" in results["oracle"]["rows"]
    assert any("no true-latent row" in note and "not on disk" in note for note in results["oracle"]["notes"])
    assert "Oracle: no true-latent row" in (tmp_path / "eval" / "table.md").read_text()
