"""Ridge probe (closed form on standardised features) and label-budget draws."""

from dataclasses import dataclass

import numpy as np
import pytest

from training.eval.budgets import draw_label_subsets, union_of_draws
from training.eval.probes import RidgeStats, episode_stats, fit_ridge, window_rows


def _explicit_ridge(x, y, alpha):
    """Reference: standardise x by its population std, centre y, solve (Xs'Xs + a I) w = Xs'y."""
    mu, sd = x.mean(0), x.std(0)
    xs = (x - mu) / sd
    w_std = np.linalg.solve(xs.T @ xs + alpha * np.eye(x.shape[1]), xs.T @ (y - y.mean(0)))
    w = w_std / sd[:, None]
    return w, y.mean(0) - mu @ w


def test_ridge_matches_explicit_formula_and_recovers_linear_map():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 7)) * np.array([1, 10, 0.1, 3, 1, 5, 2]) + 4.0  # [R, D] mixed scales
    true_w = rng.normal(size=(7, 3))
    y = x @ true_w + np.array([1.0, -2.0, 0.5])  # [R, Q] noise-free
    probe = fit_ridge(RidgeStats.from_rows(x, y), alpha=1e-3)
    ref_w, ref_b = _explicit_ridge(x, y, 1e-3)
    np.testing.assert_allclose(probe.weight, ref_w, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(probe.bias, ref_b, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(probe.predict(x), y, atol=1e-4)
    # A large alpha shrinks the standardised coefficients towards zero (intercept unpenalised).
    heavy = fit_ridge(RidgeStats.from_rows(x, y), alpha=1e9)
    np.testing.assert_allclose(heavy.predict(x), np.broadcast_to(y.mean(0), y.shape), atol=1e-2 * np.abs(y).max())


def test_streamed_statistics_equal_one_shot_and_constant_features_are_harmless():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(300, 5))
    x[:, 2] = 3.0  # constant feature: std 0 -> kept at scale 1, contributes nothing
    y = rng.normal(size=(300, 2))
    streamed = RidgeStats.zeros(5, 2)
    for part in np.array_split(np.arange(300), 4):
        streamed.add(RidgeStats.from_rows(x[part], y[part]))
    a, b = fit_ridge(streamed, 1e-3), fit_ridge(RidgeStats.from_rows(x, y), 1e-3)
    np.testing.assert_allclose(a.weight, b.weight, rtol=1e-8, atol=1e-12)
    assert np.all(np.isfinite(a.weight)) and np.all(a.weight[2] == 0.0)


def test_every_active_robot_is_a_row_with_its_window_label():
    feats = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)  # [W, N, D]
    active = np.array([[True, False, True], [False, True, False]])
    labels = np.array([[1.0, 2.0], [3.0, 4.0]])  # [W, Q]
    x, y = window_rows(feats, active, labels)
    np.testing.assert_array_equal(x, feats[[0, 0, 1], [0, 2, 1]])
    np.testing.assert_array_equal(y, labels[[0, 0, 1]])
    assert episode_stats(feats, active, labels).n == 3


@dataclass(frozen=True)
class MetaOnly:
    """Exactly the metadata a draw may read: no labels attribute exists at all."""

    __slots__ = ("index", "task", "n_robots")
    index: int
    task: str
    n_robots: int


def _pool(n_per_stratum=20):
    tasks, sizes = ("flocking", "formation", "coverage"), (10, 18)
    metas, i = [], 0
    for t in tasks:
        for n in sizes:
            for _ in range(n_per_stratum):
                metas.append(MetaOnly(i, t, n))
                i += 1
    return metas


def test_draws_are_nested_stratified_deterministic_and_label_free():
    pool = _pool()
    draws = draw_label_subsets(pool, (6, 12, 24), n_draws=5, seed=7)
    assert len(draws) == 5
    by_index = {m.index: m for m in pool}
    for d in draws:
        assert set(d.subsets[6]) <= set(d.subsets[12]) <= set(d.subsets[24])
        for k in (6, 12, 24):
            assert len(set(d.subsets[k])) == k
            strata = [(by_index[i].task, by_index[i].n_robots) for i in d.subsets[k]]
            counts = [strata.count(s) for s in set(strata)]
            assert len(set(strata)) == 6 and max(counts) == min(counts) == k // 6  # exactly balanced
    assert len({d.subsets[24] for d in draws}) == 5  # the draws differ
    again = draw_label_subsets(pool, (6, 12, 24), n_draws=5, seed=7)
    assert [d.subsets for d in again] == [d.subsets for d in draws]
    other = draw_label_subsets(pool, (6, 12, 24), n_draws=5, seed=8)
    assert [d.subsets for d in other] != [d.subsets for d in draws]
    # Draw d does not depend on how many draws were asked for.
    assert draw_label_subsets(pool, (6, 12, 24), n_draws=2, seed=7)[1].subsets == draws[1].subsets
    assert set(union_of_draws(draws)) == set().union(*(d.subsets[24] for d in draws))


def test_uneven_budget_is_balanced_within_one_and_bad_budgets_are_refused():
    pool = _pool(3)
    d = draw_label_subsets(pool, (4, 8), n_draws=1, seed=0)[0]
    strata = [(pool[i].task, pool[i].n_robots) for i in d.subsets[8]]
    counts = [strata.count(s) for s in {(m.task, m.n_robots) for m in pool}]
    assert sorted(counts) == [1, 1, 1, 1, 2, 2]
    with pytest.raises(ValueError, match="exceeds"):
        draw_label_subsets(pool, (6, 12, 24), n_draws=1, seed=0)
    with pytest.raises(ValueError, match="increasing"):
        draw_label_subsets(pool, (12, 6), n_draws=1, seed=0)
