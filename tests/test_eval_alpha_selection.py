"""Ridge alpha chosen per quantity by episode-grouped cross-validation (``training.eval.alpha_selection``),
checked against fitting and predicting the held-out rows directly."""

from __future__ import annotations

import numpy as np
import pytest

from training.eval.alpha_selection import fit_ridge_per_quantity, fold_of, heldout_errors, select_alphas
from training.eval.probes import RidgeStats, fit_ridge

GRID = (1e-3, 1e-1, 10.0, 1e3, 1e5)


def _episodes(seed: int, n_episodes: int = 6, d: int = 12, q: int = 4):
    """Episodes of correlated rows: an episode-level offset in the features (the kind of structure
    row-wise folds would over-fit), one informative quantity, one pure-noise quantity."""
    rng = np.random.default_rng(seed)
    mix = rng.normal(size=(d, q))
    mix[:, 3] = 0.0  # quantity 3 does not depend on the features
    episodes = []
    for _ in range(n_episodes):
        rows = int(rng.integers(30, 60))
        x = rng.normal(size=(rows, d)) + 3.0 * rng.normal(size=d) + np.r_[5.0, np.zeros(d - 1)]
        x[:, -1] = 2.5  # a constant feature: the probe gives it coefficient 0
        y = x @ mix + rng.normal(size=(rows, q)) * np.array([0.1, 1.0, 3.0, 1.0]) + rng.normal(size=q)
        episodes.append((x, y))
    return episodes


def _stats(episodes):
    x = np.concatenate([e[0] for e in episodes])
    y = np.concatenate([e[1] for e in episodes])
    return RidgeStats.from_rows(x, y)


def test_heldout_errors_equal_the_direct_squared_error_up_to_one_constant():
    episodes = _episodes(0)
    train, held = episodes[:4], episodes[4:]
    x_held = np.concatenate([e[0] for e in held])
    y_held = np.concatenate([e[1] for e in held])
    mean_y_train = _stats(train).sum_y / _stats(train).n
    got = heldout_errors(_stats(train), _stats(held), GRID)  # [A, Q]
    for a, alpha in enumerate(GRID):
        direct = ((y_held - fit_ridge(_stats(train), alpha).predict(x_held)) ** 2).sum(axis=0)  # [Q]
        offset = ((y_held - mean_y_train) ** 2).sum(axis=0)  # the alpha-free term left out
        np.testing.assert_allclose(got[a] + offset, direct, rtol=1e-7, atol=1e-7 * offset.max())


def test_select_alphas_picks_the_grouped_cross_validation_minimum_per_quantity():
    episodes = _episodes(1, n_episodes=9)
    order = [4, 0, 7, 2, 8, 1, 6, 3, 5]  # a draw's stratified order, not index order
    folds = fold_of(order, 3)
    assert sorted(folds.values()) == [0, 0, 0, 1, 1, 1, 2, 2, 2] and folds[4] == 0 and folds[2] == 0
    fold_stats = [_stats([episodes[i] for i in order if folds[i] == f]) for f in range(3)]
    got = select_alphas(fold_stats, GRID)
    total = np.zeros((len(GRID), 4))
    for f in range(3):
        train = [episodes[i] for i in order if folds[i] != f]
        held = [episodes[i] for i in order if folds[i] == f]
        x_held, y_held = np.concatenate([e[0] for e in held]), np.concatenate([e[1] for e in held])
        for a, alpha in enumerate(GRID):
            total[a] += ((y_held - fit_ridge(_stats(train), alpha).predict(x_held)) ** 2).sum(axis=0)
    np.testing.assert_array_equal(got, np.asarray(GRID)[total.argmin(axis=0)])
    # the quantity the features do not predict is shrunk to the largest alpha: its probe is the constant
    assert got[3] == GRID[-1] and got[0] < GRID[-1]


def test_a_probe_with_one_alpha_per_quantity_is_each_column_of_its_own_fit():
    stats = _stats(_episodes(2))
    alphas = np.array([1e-3, 1e3, 1e-3, 1e5])
    probe = fit_ridge_per_quantity(stats, alphas)
    for q, alpha in enumerate(alphas):
        single = fit_ridge(stats, float(alpha))
        np.testing.assert_allclose(probe.weight[:, q], single.weight[:, q], rtol=1e-12)
        assert probe.bias[q] == pytest.approx(single.bias[q], rel=1e-12)
    np.testing.assert_array_equal(probe.alpha, alphas)


def test_cross_validation_needs_two_folds_with_rows():
    stats = _stats(_episodes(3, n_episodes=2))
    with pytest.raises(ValueError, match="two folds"):
        select_alphas([stats, RidgeStats.zeros(12, 4)], GRID)


# ---------------------------------------------------------------- in the evaluation pipeline


def test_score_run_with_an_alpha_grid_matches_brute_force_grouped_cross_validation():
    from test_eval_reference import SCALES, UnevenSource, ref_ridge
    from training.eval.pipeline import EvalConfig, make_draws, score_run

    families = ("id_test",)
    cfg = EvalConfig(families=families, n_draws=2, budgets=(3, 6), ridge_alpha_grid=GRID, cv_folds=3)
    source = UnevenSource(2, 0.8, families)
    scores = score_run(source, cfg, SCALES)
    pool = {m.index: p for p, m in enumerate(source.episodes("train"))}

    def rows(episodes, attr):
        x, y = [], []
        for ep in episodes:
            p = source.predict("train", pool[ep])
            f = getattr(p, attr)
            x.append(f[p.active].astype(float))
            y.append(np.repeat(p.labels.astype(float), p.active.sum(axis=1), axis=0))
        return np.concatenate(x), np.concatenate(y)

    for f_idx, (kind, attr) in enumerate((("z", "z_hat"), ("h", "h"))):
        for d, draw in enumerate(make_draws(source, cfg)):
            for k, budget in enumerate(cfg.budgets):
                subset = [e for e in draw.order if e in draw.subsets[budget]]  # draw order: folds by position
                errors = np.zeros((len(GRID), 10))
                for fold in range(3):
                    x_tr, y_tr = rows([e for i, e in enumerate(subset) if i % 3 != fold], attr)
                    x_ho, y_ho = rows([e for i, e in enumerate(subset) if i % 3 == fold], attr)
                    for a, alpha in enumerate(GRID):
                        errors[a] += ((y_ho - ref_ridge(x_tr, y_tr, alpha)(x_ho)) ** 2).sum(axis=0)
                expected = np.asarray(GRID)[errors.argmin(axis=0)]
                np.testing.assert_array_equal(scores.alphas[kind][k, d], expected)
                # and the scored probe is the full-subset ridge at those alphas, column by column
                x_all, y_all = rows(subset, attr)
                p = source.predict("id_test", 0)
                feats = getattr(p, attr).astype(float)
                decoded = np.stack([ref_ridge(x_all, y_all, alpha)(feats)[..., q] for q, alpha in enumerate(expected)],
                                   axis=-1)  # [W, N, Q]
                valid = p.active.any(axis=1)
                err = ((decoded - p.labels[:, None].astype(float)) / SCALES) ** 2  # [W, N, Q]
                per_window = (err * p.active[..., None]).sum(axis=1) / np.maximum(p.active.sum(axis=1), 1)[:, None]
                np.testing.assert_allclose(scores.acc["id_test"][0, f_idx, k, d], per_window[valid].mean(axis=0),
                                           rtol=1e-5)


def test_the_alpha_grid_is_checked_marked_and_keyed_apart_from_the_fixed_alpha():
    from training.eval.pipeline import EvalConfig, EvalConfigError

    paper = EvalConfig()
    assert "ridge_alpha_grid" not in paper.run_cache_key() and "cv_folds" not in paper.run_cache_key()
    grid = EvalConfig(ridge_alpha_grid=GRID)
    assert "ridge_alpha" not in grid.run_cache_key() and grid.run_cache_key()["cv_folds"] == 3
    assert EvalConfig(ridge_alpha_grid=GRID, ridge_alpha=5.0).run_cache_key() == grid.run_cache_key()  # unused
    assert grid.protocol_deviations() == ["ridge_alpha_grid = 0.001,0.1,10,1000,100000 (paper: none)"]
    assert EvalConfig(cv_folds=5).protocol_deviations() == []  # folds do nothing without a grid
    for bad, match in (({"ridge_alpha_grid": (10.0, 1.0)}, "increasing"), ({"ridge_alpha_grid": (0.0, 1.0)}, "positive"),
                       ({"ridge_alpha_grid": (1.0, float("nan"))}, "finite"), ({"cv_folds": 1}, ">= 2"),
                       ({"ridge_alpha_grid": GRID, "budgets": (2, 4), "cv_folds": 3}, "smallest label budget")):
        with pytest.raises(EvalConfigError, match=match):
            EvalConfig(**bad)


def test_swarm_eval_parses_the_grid_and_reports_the_chosen_alphas(smoke_data_dir, tmp_path):
    import json

    from agents import Agent
    from training import cli_eval
    from training.data import open_dataset

    manifest_sha = open_dataset(smoke_data_dir).manifest_sha256
    runs = []
    for method in ("cs-jepa", "future-recon"):
        run = tmp_path / f"{method}-seed0"
        run.mkdir()
        Agent(seed=0).export(run / "deploy.pt", {"method": method, "seed": 0})
        (run / "config.json").write_text(json.dumps({"config": {"method": method, "seed": 0},
                                                     "dataset_manifest_sha256": manifest_sha,
                                                     "stage0_sha256": "a" * 64}))
        runs.append(str(run))
    out = tmp_path / "eval"
    assert cli_eval.main(["--data", str(smoke_data_dir), "--runs", *runs, "--out", str(out), "--preset", "smoke",
                          "--no-progress", "--set", "families=id_test", "--set", "ridge_alpha_grid=0.001,10,1e5",
                          "--set", "cv_folds=2"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["config"]["ridge_alpha_grid"] == [0.001, 10.0, 1e5]
    assert "ridge_alpha_grid = 0.001,10,100000 (paper: none)" in results["protocol_deviations"]
    chosen = np.asarray(results["selected_ridge_alpha"]["cs-jepa-seed0"]["z"])  # [K, Dr, Q]
    assert chosen.shape == (3, 3, 10) and set(chosen.ravel()) <= {0.001, 10.0, 1e5}
    table = (out / "table.md").read_text()
    assert "Ridge alpha chosen per quantity by 2-fold cross-validation" in table
    assert table.count("| Quantity | CS-JEPA, 2 labels |") == 2
