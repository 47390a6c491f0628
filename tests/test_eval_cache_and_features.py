"""Evaluation: what the score cache key covers, which episodes the random-Fourier map is fitted
on, and the reported scales when quantities are excluded."""

from __future__ import annotations

import json

import numpy as np
import pytest

from training.data import open_dataset

def test_cache_key_changes_with_the_checkpoint_and_the_draw_seed():
    """A retrained checkpoint, other label draws (seed, count) or another label split never reuse
    cached scores."""
    from training.eval.pipeline import EvalConfig
    from training.eval.score_cache import cache_key

    scales = np.ones(10)
    key = cache_key("a" * 64, "b" * 64, EvalConfig(), scales)
    assert key != cache_key("d" * 64, "b" * 64, EvalConfig(), scales)
    assert key != cache_key("a" * 64, "b" * 64, EvalConfig(draw_seed=1), scales)
    assert key != cache_key("a" * 64, "b" * 64, EvalConfig(n_draws=4), scales)
    assert key != cache_key("a" * 64, "b" * 64, EvalConfig(label_split="ring", families=("id_test",)), scales)


def test_random_fourier_standardisation_reads_only_the_label_pool():
    """The feature map (mean / std / bandwidth) is fitted on the draws' label-pool episodes,
    never on the evaluation families."""
    from test_eval_endpoints import SyntheticSource
    from training.eval.budgets import union_of_draws
    from training.eval.pipeline import EvalConfig, fit_feature_maps, make_draws

    cfg = EvalConfig(families=("id_test",), n_draws=2, budgets=(6, 12), probe_features="random_fourier",
                     fourier_features=64)
    source = SyntheticSource(0.5, 0, cfg.families)
    draws = make_draws(source, cfg)
    maps = fit_feature_maps(source, cfg, draws)
    used = union_of_draws(draws)
    position_of = {m.index: p for p, m in enumerate(source.episodes("train"))}
    assert sorted(source.loaded) == sorted(("train", position_of[i]) for i in used)
    rows = []
    for i in used:
        pred = source.predict("train", position_of[i])
        rows.append(np.asarray(pred.z_hat, dtype=np.float64)[pred.active])
    np.testing.assert_allclose(maps["z"].mean, np.concatenate(rows).mean(axis=0), rtol=1e-9, atol=1e-12)


def _untrained_pair(root, data_dir) -> list[str]:
    """Run folders of an untrained seed-0 agent under both methods' names, on ``data_dir``."""
    from agents import Agent

    manifest = open_dataset(data_dir).manifest_sha256
    runs = []
    for method in ("cs-jepa", "future-recon"):
        run = root / "runs" / f"{method}-seed0"
        run.mkdir(parents=True)
        Agent(seed=0).export(run / "deploy.pt", {"method": method, "seed": 0})
        (run / "config.json").write_text(json.dumps({"config": {"method": method, "seed": 0},
                                                     "dataset_manifest_sha256": manifest,
                                                     "stage0_sha256": "a" * 64}))
        runs.append(str(run))
    return runs


@pytest.fixture(scope="module")
def excluded_eval(smoke_data_dir, tmp_path_factory):
    from training import cli_eval

    root = tmp_path_factory.mktemp("r2eval")
    runs = _untrained_pair(root, smoke_data_dir)
    out = root / "eval"
    assert cli_eval.main(["--data", str(smoke_data_dir), "--runs", *runs, "--out", str(out), "--preset", "smoke",
                          "--no-progress", "--set", "families=id_test",
                          "--set", "exclude_quantities=cluster_count"]) == 0
    return json.loads((out / "results.json").read_text())


def test_reported_scales_follow_the_excluded_quantities(excluded_eval, smoke_data_dir):
    """results.json lists the scales of exactly the quantities it scores."""
    from physics_server.collective import QUANTITY_NAMES
    from training.data import open_dataset
    from training.eval.scales import fixed_scales

    scales = fixed_scales(open_dataset(smoke_data_dir).manifest["config"])  # the dataset's world's
    kept = [i for i, name in enumerate(QUANTITY_NAMES) if name != "cluster_count"]
    assert excluded_eval["quantity_names"] == [QUANTITY_NAMES[i] for i in kept]
    assert excluded_eval["quantity_scales"] == pytest.approx([float(scales[i]) for i in kept])
    assert len(excluded_eval["label_variance_in_scale_units"]["id_test"]) == len(kept)
    assert "exclude_quantities = cluster_count (paper: none)" in excluded_eval["protocol_deviations"]



def test_label_variance_scaling_reuses_the_cache_and_divides_by_the_reported_variances(smoke_data_dir, tmp_path):
    """`--set quantity_scaling=label_variance` rescores nothing; each per-quantity AUC is the fixed
    one divided by the reported label variance (E_acc) or by it times s_d^2 (E_agr)."""
    import shutil

    from training import cli_eval

    runs = _untrained_pair(tmp_path, smoke_data_dir)
    common = ["--data", str(smoke_data_dir), "--runs", *runs, "--preset", "smoke", "--no-progress",
              "--set", "families=id_test,ring",
              "--set", "exclude_quantities=collision_fraction"]  # no collision in the smoke families: flat
    assert cli_eval.main([*common, "--out", str(tmp_path / "fixed")]) == 0
    shutil.copytree(tmp_path / "fixed" / "cache", tmp_path / "scaled" / "cache")
    assert cli_eval.main([*common, "--out", str(tmp_path / "scaled"), "--set", "quantity_scaling=label_variance"]) == 0
    fixed, scaled = (json.loads((tmp_path / name / "results.json").read_text()) for name in ("fixed", "scaled"))
    assert all(meta["from_cache"] for meta in scaled["runs"].values())
    assert "quantity_scaling = label_variance (paper: fixed)" in scaled["protocol_deviations"]
    assert "quantity_scaling" not in " ".join(fixed["protocol_deviations"])
    variance = np.asarray(scaled["label_variance_in_scale_units"]["equal_weighted"])  # [Q]
    scales = np.asarray(scaled["quantity_scales"])
    for run_id in fixed["per_run"]:
        for kind in ("z", "h"):
            for metric, divisor in (("acc", variance), ("agr", variance * scales**2)):
                for group in ("id_test", "ring", "equal_weighted"):
                    plain = np.asarray(fixed["per_run"][run_id][kind][metric][group]["per_quantity_auc"])
                    new = scaled["per_run"][run_id][kind][metric][group]["per_quantity_auc"]
                    assert new == pytest.approx((plain / divisor).tolist(), rel=1e-9)
    assert "divided by the variance of its scored labels" in (tmp_path / "scaled" / "table.md").read_text()
