"""Aggregation of paired runs, the Table-III markdown, figures, and the per-run score cache."""

import json

import numpy as np
import pytest

from training.eval.cohort import ScoredRun, pair_runs, summarise_runs
from training.eval.pipeline import EvalConfig, EvalConfigError, RunScores
from training.eval.score_cache import cache_key, load_scores, save_scores
from training.eval.reports import markdown_report, write_reports

SCALES = np.ones(10)  # the fixed quantity scales s_d enter the cache key

FAMILIES = ("id_test", "ring", "mutual_knn", "size_ood")
TASKS = ["flocking", "formation", "coverage"] * 2


def _scores(level: float, seed: int) -> RunScores:
    """Synthetic scores [E=6, F=2, K=3, Dr=5, Q=10]: error `level`, falling with the budget."""
    rng = np.random.default_rng(seed)
    budget_factor = np.array([1.0, 0.7, 0.5])[None, None, :, None, None]
    acc = {f: level * budget_factor * (1 + 0.1 * rng.random((6, 2, 3, 5, 10))) for f in FAMILIES}
    agr = {f: 0.5 * level * budget_factor * (1 + 0.1 * rng.random((6, 2, 3, 5, 10))) for f in FAMILIES}
    return RunScores(tasks={f: list(TASKS) for f in FAMILIES}, acc=acc, agr=agr)


def _runs(n_seeds=5):
    runs = []
    for s in range(n_seeds):
        runs.append(ScoredRun(f"future-recon-seed{s}", "future-recon", s, _scores(2.0, 100 + s)))
        runs.append(ScoredRun(f"cs-jepa-seed{s}", "cs-jepa", s, _scores(1.0, 200 + s)))
    return runs


def _results(cfg, runs):
    return {"config": cfg.to_dict(), "dataset_manifest_sha256": "0" * 64, **summarise_runs(runs, cfg)}


def test_summary_values_effects_and_reductions():
    cfg = EvalConfig(n_bootstrap=2000)
    runs = _runs()
    results = _results(cfg, runs)
    ref = results["per_run"]["future-recon-seed0"]["z"]["acc"]["ring"]
    # AUC = .25 E6 + .5 E12 + .25 E24 of the draw-averaged, task-balanced budget values.
    assert ref["auc"] == pytest.approx(float(np.dot([0.25, 0.5, 0.25], ref["by_budget"])))
    tb = runs[0].scores.acc["ring"][:, 0].reshape(2, 3, 3, 5, 10).mean(axis=0)  # tasks repeat: [3,K,Dr,Q]
    assert ref["by_budget"] == pytest.approx(tb.mean(axis=(0, 2, 3)).tolist())
    eq = results["per_run"]["cs-jepa-seed1"]["h"]["agr"]["equal_weighted"]["auc"]
    fams = [results["per_run"]["cs-jepa-seed1"]["h"]["agr"][f]["auc"] for f in FAMILIES]
    assert eq == pytest.approx(np.mean(fams))
    effect = results["effects"]["z"]["acc"]["equal_weighted"]["auc"]
    assert effect["n_favourable"] == 5 and effect["p_value"] == pytest.approx(0.0625)
    assert 0 < effect["ci_low"] <= effect["mean"] <= effect["ci_high"]
    assert len(results["effects"]["z"]["agr"]["size_ood"]["per_quantity_auc"]) == 10
    assert results["relative_auc_reduction_pct"]["z"]["acc"]["id_test"] == pytest.approx(50.0, abs=3.0)
    curve = results["learning_curves"]["z"]["acc"]["cs-jepa"]["equal_weighted"]
    assert [c["budget"] for c in curve] == [6, 12, 24] and curve[0]["mean"] > curve[2]["mean"]
    json.dumps(results)  # JSON-serialisable


def test_markdown_table_and_figures(tmp_path):
    cfg = EvalConfig(n_bootstrap=500)
    results = _results(cfg, _runs(3))
    text = markdown_report(results)
    for row in ("| ID |", "| Ring OOD |", "| Mutual-kNN |", "| Size OOD |", "| Equal-weighted |"):
        assert text.count(row) == 2  # Z_hat table and h table
    assert "3/3 / 3/3" in text and "0.250000" in text  # 3/3 favourable -> p = 2/8
    # Per-quantity block: ten rows per probe whose accuracy shares add up to ~100 %.
    rows = [line for line in text.splitlines() if line.startswith("| quantity ")]
    assert len(rows) == 20
    shares = [float(line.split("|")[4].strip().rstrip(" %")) for line in rows[:10]]
    assert sum(shares) == pytest.approx(100.0, abs=10 * 0.5)  # each share is rounded to 1 %
    written = write_reports(results, tmp_path)
    assert [p.name for p in written] == ["table.md", "learning_curve.png", "auc_reduction.png", "seed_effects.png"]
    for png in written[1:]:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_the_constant_probe_is_reported_next_to_both_methods_only_where_present(tmp_path):
    from training.eval.constant_probe import constant_probe_summary

    cfg = EvalConfig(n_bootstrap=500)
    results = _results(cfg, _runs(3))
    assert "constant probe" not in markdown_report(results).lower()  # results written before it existed
    floor = _scores(1.5, 7)
    floor.agr = {f: np.zeros_like(v) for f, v in floor.agr.items()}  # a constant agrees with itself
    results["constant_probe"] = {"acc": constant_probe_summary(floor, cfg)}
    text = markdown_report(results)
    curve_rows = [line for line in text.splitlines() if line.startswith("| Constant probe (label mean) |")]
    assert len(curve_rows) == 2  # Z_hat and h curve tables
    by_budget = results["constant_probe"]["acc"]["equal_weighted"]["by_budget"]
    assert curve_rows[0].split("|")[2].strip() == f"{by_budget[0]:.6f}".replace("0.", ".", 1)
    rows = [line.split("|") for line in text.splitlines() if line.startswith("| all (E_acc AUC) |")]
    assert len(rows) == 2
    for kind, row in zip(("z", "h"), rows):
        for method, column in (("cs-jepa", 5), ("future-recon", 6)):
            auc = np.mean([results["per_run"][f"{method}-seed{s}"][kind]["acc"]["equal_weighted"]["auc"]
                           for s in range(3)])
            assert float(row[column]) == pytest.approx(auc / results["constant_probe"]["acc"]["equal_weighted"]["auc"],
                                                       abs=0.006)
    assert len([line for line in text.splitlines() if line.startswith("| quantity 3 |")]) == 4  # 2 tables x 2 probes
    write_reports(results, tmp_path)  # the learning curve draws the constant's line


def test_quantity_shares_are_left_out_when_the_accuracy_delta_may_be_zero():
    cfg = EvalConfig(n_bootstrap=500)
    results = _results(cfg, _runs(3))
    effect = results["effects"]["z"]["acc"]["equal_weighted"]["auc"]
    assert effect["ci_low"] > 0  # CS-JEPA clearly better: the shares are given
    rows = [line.split("|") for line in markdown_report(results).splitlines() if line.startswith("| quantity ")]
    assert all(row[4].strip().endswith("%") for row in rows)
    effect["ci_low"] = -effect["ci_high"]  # an interval that covers zero
    rows = [line.split("|") for line in markdown_report(results).splitlines() if line.startswith("| quantity ")]
    assert [row[4].strip() for row in rows[:10]] == ["-"] * 10  # the Z_hat block
    assert all(row[4].strip().endswith("%") for row in rows[10:])  # the h block's delta is unchanged


def test_pairing_refuses_unpaired_duplicate_and_unknown_runs():
    scores = _scores(1.0, 0)
    with pytest.raises(EvalConfigError, match="no future-recon partner"):
        pair_runs([ScoredRun("a", "cs-jepa", 0, scores)])
    with pytest.raises(EvalConfigError, match="two cs-jepa runs"):
        pair_runs([ScoredRun("a", "cs-jepa", 0, scores), ScoredRun("b", "cs-jepa", 0, scores)])
    with pytest.raises(EvalConfigError, match="unknown method"):
        pair_runs([ScoredRun("a", "supervised", 0, scores)])
    pairs = pair_runs(_runs(2)[::-1])
    assert [(s, r.run_id, c.run_id) for s, r, c in pairs] == [
        (0, "future-recon-seed0", "cs-jepa-seed0"), (1, "future-recon-seed1", "cs-jepa-seed1")]


def test_score_cache_round_trip_and_key(tmp_path):
    cfg = EvalConfig()
    key = cache_key("a" * 64, "b" * 64, cfg, SCALES)
    assert key != cache_key("a" * 64, "c" * 64, cfg, SCALES)  # another dataset
    assert key != cache_key("a" * 64, "b" * 64, EvalConfig(window_stride=2), SCALES)  # another protocol
    assert key == cache_key("a" * 64, "b" * 64, EvalConfig(n_bootstrap=99), SCALES)  # statistics only
    assert key != cache_key("a" * 64, "b" * 64, cfg, 2 * SCALES)  # other quantity scales, other scores
    scores = _scores(1.0, 3)
    path = tmp_path / "cache" / "run.npz"
    save_scores(path, key, scores)
    loaded = load_scores(path, key, FAMILIES)
    np.testing.assert_array_equal(loaded.acc["ring"], scores.acc["ring"])
    assert loaded.tasks["size_ood"] == TASKS
    assert load_scores(path, "other", FAMILIES) is None
    path.write_bytes(b"corrupt")
    assert load_scores(path, key, FAMILIES) is None


def test_config_is_strict():
    with pytest.raises(EvalConfigError, match="unknown"):
        EvalConfig.from_dict({"alpha": 1.0})
    with pytest.raises(EvalConfigError):
        EvalConfig(budgets=(6, 12), auc_weights=(0.25, 0.5, 0.25))
    assert EvalConfig.from_dict(EvalConfig().to_dict()) == EvalConfig()


NAMES = [f"q{i}" for i in range(10)]


def test_excluded_quantities_are_left_out_of_every_endpoint():
    runs = _runs(3)
    full = summarise_runs(runs, EvalConfig(n_bootstrap=200), NAMES)
    cut = summarise_runs(runs, EvalConfig(n_bootstrap=200, exclude_quantities=("q6", "q2")), NAMES)
    assert full["quantity_names"] == NAMES
    assert cut["quantity_names"] == [n for n in NAMES if n not in ("q6", "q2")]
    for run_id in full["per_run"]:
        for metric in ("acc", "agr"):
            whole = full["per_run"][run_id]["z"][metric]["equal_weighted"]
            part = cut["per_run"][run_id]["z"][metric]["equal_weighted"]
            kept = [q for i, q in enumerate(whole["per_quantity_auc"]) if NAMES[i] not in ("q6", "q2")]
            assert part["per_quantity_auc"] == pytest.approx(kept)
            assert part["auc"] == pytest.approx(np.mean(kept))  # the mean over the kept eight
    assert len(cut["effects"]["h"]["acc"]["ring"]["per_quantity_auc"]) == 8
    text = markdown_report({"config": EvalConfig(n_bootstrap=200, exclude_quantities=("q6", "q2")).to_dict(),
                            "dataset_manifest_sha256": "0" * 64, **cut})
    assert "left out: q6, q2" in text and len([ln for ln in text.splitlines() if ln.startswith("| q")]) == 16
    spread = {"equal_weighted": [1.0] * 7 + [3.0]}  # the label-spread column, where results carry it
    text = markdown_report({"config": EvalConfig(n_bootstrap=200, exclude_quantities=("q6", "q2")).to_dict(),
                            "dataset_manifest_sha256": "0" * 64, **cut, "label_variance_in_scale_units": spread})
    assert "| 3.0000 (30 %) |" in text and text.count("| 1.0000 (10 %) |") == 14


def test_excluded_quantities_are_checked_and_do_not_change_the_cache_key():
    with pytest.raises(EvalConfigError, match="unknown quantity nope"):
        EvalConfig(exclude_quantities=("nope",)).kept_quantities(NAMES)
    with pytest.raises(EvalConfigError, match="no quantity"):
        EvalConfig(exclude_quantities=tuple(NAMES)).kept_quantities(NAMES)
    with pytest.raises(EvalConfigError, match="twice"):
        EvalConfig(exclude_quantities=("q1", "q1"))
    with pytest.raises(EvalConfigError, match="needs the quantity names"):
        summarise_runs(_runs(2), EvalConfig(n_bootstrap=50, exclude_quantities=("q1",)))
    assert cache_key("a" * 64, "b" * 64, EvalConfig(), SCALES) == cache_key("a" * 64, "b" * 64,
                                                                    EvalConfig(exclude_quantities=("q1",)), SCALES)


def test_configs_that_would_leak_are_refused():
    with pytest.raises(EvalConfigError, match="own training episodes"):
        EvalConfig(label_split="id_test")  # id_test is a scored family by default
    with pytest.raises(EvalConfigError, match="selects the checkpoint"):
        EvalConfig(families=("id_test", "model_selection"))
    with pytest.raises(EvalConfigError, match="selects the checkpoint"):
        EvalConfig(label_split="model_selection")
    EvalConfig(label_split="ring", families=("id_test",))  # another pool, other families: allowed


def test_protocol_deviations_name_every_departure_from_the_paper_and_reach_the_table():
    assert EvalConfig().protocol_deviations() == []
    assert EvalConfig(draw_seed=3, stats_seed=4).protocol_deviations() == []  # seeds are not the protocol
    cfg = EvalConfig(n_bootstrap=200, ridge_alpha=10.0, budgets=(2, 4, 8))
    assert cfg.protocol_deviations() == ["ridge_alpha = 10 (paper: 0.001)", "budgets = 2,4,8 (paper: 6,12,24)",
                                         "n_bootstrap = 200 (paper: 10000)"]
    summary = summarise_runs(_runs(3), EvalConfig(n_bootstrap=200), NAMES)
    text = markdown_report({"config": cfg.to_dict(), "protocol_deviations": cfg.protocol_deviations(),
                            "dataset_manifest_sha256": "0" * 64, **summary})
    assert "**Not the paper's protocol" in text and "ridge_alpha = 10 (paper: 0.001); budgets" in text
    paper = markdown_report({"config": EvalConfig().to_dict(), "protocol_deviations": [],
                             "dataset_manifest_sha256": "0" * 64, **summary})
    assert "protocol" not in paper


def test_runs_trained_off_the_paper_preset_are_named_in_the_protocol_line():
    """The committed runs' own config.json: the replication is the paper's stage-1 protocol, the
    100-epoch and bfloat16 runs are not, and a report over runs that differ names each run."""
    from pathlib import Path

    from training.config import stage1_deviations
    from training.eval.runs import RunRecord, training_deviations

    root = Path(__file__).resolve().parents[1] / "results"

    def deviations(run: str) -> list[str]:
        return stage1_deviations(json.loads((root / run / "config.json").read_text())["config"])

    # The replication's records predate matmul_precision: a missing field had its default.
    assert deviations("replication/runs/cs-jepa-seed0") == deviations("replication/runs/future-recon-seed3") == []
    assert deviations("longer_training/future-recon-100ep") == ["epochs = 100 (paper: 50)"]
    assert deviations("matmul_precision/future-recon-bf16") == ["matmul_precision = bfloat16 (paper: float32)"]

    def record(run_id: str, devs: tuple[str, ...]) -> RunRecord:
        return RunRecord(run_id, Path(run_id), "cs-jepa", 0, "0" * 64, None, None, training_deviations=devs)

    paper, longer = record("a", ()), record("b", ("epochs = 100 (paper: 50)",))
    assert training_deviations([paper, record("c", ())]) == []
    assert training_deviations([longer, record("d", longer.training_deviations)]) == [
        "stage-1 training epochs = 100 (paper: 50)"]
    assert training_deviations([paper, longer]) == ["stage-1 training of b: epochs = 100 (paper: 50)"]


def test_config_values_written_as_set_text_parse_back_exactly():
    """``set_text`` is what --set parses: every field of both stages' presets survives the trip."""
    from training.config import preset, set_text

    for name in ("paper", "smoke"):
        for stage in ("stage0", "stage1"):
            cfg = preset(name, stage)
            changed = cfg.replace(lr=cfg.lr * (1 + 1e-15) + 1.2345678901234567e-9)  # needs all 17 digits
            text = [f"{key}={set_text(value)}" for key, value in changed.to_dict().items()]
            assert cfg.with_overrides(text) == changed


def test_label_variance_scaling_reweighs_every_quantity_of_every_endpoint():
    runs = _runs(3)
    rng = np.random.default_rng(7)
    weights = {"acc": rng.uniform(0.5, 3.0, 10), "agr": rng.uniform(0.5, 3.0, 10)}
    fixed = summarise_runs(runs, EvalConfig(n_bootstrap=200), NAMES)
    cfg = EvalConfig(n_bootstrap=200, quantity_scaling="label_variance")
    scaled = summarise_runs(runs, cfg, NAMES, weights)
    for run_id in fixed["per_run"]:
        for kind in ("z", "h"):
            for metric in ("acc", "agr"):
                for group in (*FAMILIES, "equal_weighted"):
                    plain = fixed["per_run"][run_id][kind][metric][group]
                    new = scaled["per_run"][run_id][kind][metric][group]
                    expected = np.asarray(plain["per_quantity_auc"]) * weights[metric]
                    assert new["per_quantity_auc"] == pytest.approx(expected.tolist())
                    assert new["auc"] == pytest.approx(expected.mean())  # the mean over the ten, reweighted
    effect = scaled["effects"]["z"]["acc"]["equal_weighted"]["auc"]
    ref = [scaled["per_run"][f"future-recon-seed{s}"]["z"]["acc"]["equal_weighted"]["auc"] for s in range(3)]
    cand = [scaled["per_run"][f"cs-jepa-seed{s}"]["z"]["acc"]["equal_weighted"]["auc"] for s in range(3)]
    assert effect["mean"] == pytest.approx(np.mean(np.subtract(ref, cand)))
    assert "quantity_scaling = label_variance (paper: fixed)" in cfg.protocol_deviations()
    text = markdown_report({"config": cfg.to_dict(), "dataset_manifest_sha256": "0" * 64, **scaled})
    assert "divided by the variance of its scored labels" in text
    assert "divided by the variance" not in markdown_report(_results(EvalConfig(n_bootstrap=200), runs))


def test_label_variance_scaling_is_checked_and_does_not_change_the_cache_key():
    weights = {"acc": np.ones(10), "agr": np.ones(10)}
    with pytest.raises(EvalConfigError, match="quantity_scaling must be one of fixed, label_variance"):
        EvalConfig(quantity_scaling="std")
    with pytest.raises(EvalConfigError, match="missing"):
        summarise_runs(_runs(2), EvalConfig(n_bootstrap=50, quantity_scaling="label_variance"), NAMES)
    with pytest.raises(EvalConfigError, match="given but unused"):
        summarise_runs(_runs(2), EvalConfig(n_bootstrap=50), NAMES, weights)
    assert cache_key("a" * 64, "b" * 64, EvalConfig(), SCALES) == cache_key(
        "a" * 64, "b" * 64, EvalConfig(quantity_scaling="label_variance"), SCALES)
    cfg = EvalConfig(quantity_scaling="label_variance")
    assert EvalConfig.from_dict(cfg.to_dict()) == cfg
