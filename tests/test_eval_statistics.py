"""Outer-seed statistics against hand-computed small cases."""

import numpy as np
import pytest

from training.eval.statistics import EXACT_MAX_SEEDS, bootstrap_mean_ci, mean_ci, paired_effect, sign_flip_p_value


def test_all_positive_seeds_give_the_minimal_exact_p():
    assert sign_flip_p_value(np.linspace(0.1, 1.2, 12)) == pytest.approx(2 / 4096)  # 0.000488
    assert sign_flip_p_value(np.array([0.3, 0.1, 0.2, 0.5, 0.4])) == pytest.approx(0.0625)


def test_mixed_case_by_hand():
    # Sums of +-1 +-2 +-0.5 are {3.5, 2.5, 1.5, 0.5, -0.5, -1.5, -2.5, -3.5}; observed 2.5 ->
    # |sum| >= 2.5 for 4 of 8 patterns.
    assert sign_flip_p_value(np.array([1.0, 2.0, -0.5])) == pytest.approx(0.5)
    # [3, -1, 1, 1]: observed sum 4.  With the 3 kept positive, |3 + x| >= 4 needs the three
    # flipped ones to sum to x >= 1 (4 of 8 patterns); mirrored for -3 -> 8/16.
    assert sign_flip_p_value(np.array([3.0, -1.0, 1.0, 1.0])) == pytest.approx(0.5)
    # Ties count as extreme: [1, 1] -> sums {2, 0, 0, -2}, observed 2 -> 2/4.
    assert sign_flip_p_value(np.array([1.0, 1.0])) == pytest.approx(0.5)
    # Zero effect: every pattern is at least as extreme.
    assert sign_flip_p_value(np.zeros(4)) == pytest.approx(1.0)


def test_the_same_deltas_and_seed_give_the_same_p_value():
    for n in (24, EXACT_MAX_SEEDS + 4):  # the exact path and the Monte-Carlo path
        deltas = np.random.default_rng(0).normal(0.3, 1.0, n)
        a, b = sign_flip_p_value(deltas, seed=3), sign_flip_p_value(deltas, seed=3)
        assert a == b and 0.0 < a <= 1.0


def test_the_exact_path_reaches_up_to_its_limit():
    # EXACT_MAX_SEEDS all-positive seeds: exactly the 2 all-same-sign patterns of 2^n, which no
    # Monte-Carlo estimate (>= 1 / (n_resamples + 1)) could give.
    n = EXACT_MAX_SEEDS
    assert sign_flip_p_value(np.linspace(0.5, 1.5, n)) == 2 / 2.0 ** n


def test_the_monte_carlo_path_is_two_sided():
    # Beyond the exact limit: flipping every sign gives the same p, and it is about twice the
    # one-sided p of the same permutation test (not the one-sided value itself).
    import scipy.stats

    deltas = np.random.default_rng(1).normal(0.15, 1.0, EXACT_MAX_SEEDS + 5)  # one-sided p ~0.27
    two = sign_flip_p_value(deltas, n_resamples=40_000, seed=1)
    assert two == pytest.approx(sign_flip_p_value(-deltas, n_resamples=40_000, seed=1), abs=0.01)
    greater = scipy.stats.permutation_test((deltas, np.zeros_like(deltas)), lambda a, b, axis: np.mean(a - b, axis=axis),
                                           permutation_type="samples", alternative="greater", n_resamples=40_000,
                                           vectorized=True, rng=np.random.default_rng(2)).pvalue
    assert 0.05 < greater < 0.45  # a moderate effect, so one- and two-sided differ clearly
    assert two == pytest.approx(2 * greater, rel=0.1)


def test_a_zero_delta_is_not_a_favourable_seed():
    effect = paired_effect(np.array([1.0, 2.0, 3.0]), np.array([1.0, 1.0, 4.0]), n_resamples=200)
    assert effect.n_favourable == 1  # deltas 0, +1, -1


def test_percentile_bootstrap_matches_a_direct_percentile_computation():
    deltas = np.array([0.5, 1.0, 1.5, 3.0, 0.2, 0.9])
    low, high = bootstrap_mean_ci(deltas, n_resamples=10_000, seed=0)
    assert low < deltas.mean() < high and deltas.min() <= low and high <= deltas.max()
    # Independent re-implementation (different generator draws): close, not identical.
    rng = np.random.default_rng(123)
    means = deltas[rng.integers(0, 6, size=(200_000, 6))].mean(axis=1)
    ref = np.percentile(means, [2.5, 97.5])
    assert low == pytest.approx(ref[0], abs=0.05) and high == pytest.approx(ref[1], abs=0.05)
    assert bootstrap_mean_ci(deltas, seed=0) == (low, high)  # same seed -> same interval
    assert bootstrap_mean_ci(np.array([0.7]), seed=0) == (0.7, 0.7)  # degenerate: one seed


def test_paired_effect_sign_convention_and_counts():
    reference = np.array([2.0, 3.0, 1.0, 4.0, 2.0])  # e.g. Future-Recon AUC per seed
    candidate = np.array([1.0, 1.0, 1.5, 1.0, 1.0])  # CS-JEPA
    effect = paired_effect(reference, candidate, n_resamples=2000, seed=1)
    assert effect.mean == pytest.approx(np.mean(reference - candidate))
    assert effect.n_favourable == 4 and effect.n_seeds == 5
    # deltas [1, 2, -0.5, 3, 1]: sum 6.5; patterns with |sum| >= 6.5 are the all-same-sign ones
    # and the flip of the -0.5 alone (sum 7.5) -> 4/32.
    assert effect.p_value == pytest.approx(4 / 32)
    assert effect.to_dict()["deltas"] == [1.0, 2.0, -0.5, 3.0, 1.0]
    m, lo, hi = mean_ci(np.array([1.0, 2.0, 3.0]), n_resamples=2000)
    assert m == 2.0 and lo < m < hi
    with pytest.raises(ValueError):
        paired_effect(np.ones(3), np.ones(4))


def test_a_different_seed_gives_a_different_bootstrap_interval():
    deltas = np.array([0.5, 1.0, 1.5, 3.0, 0.2, 0.9])
    a = bootstrap_mean_ci(deltas, n_resamples=2000, seed=0)
    b = bootstrap_mean_ci(deltas, n_resamples=2000, seed=1)
    assert a != b  # the seed reaches the resampling generator
    assert a == pytest.approx(b, abs=0.2)  # ...and only moves the Monte Carlo error
    ref = np.array([2.0, 3.0, 1.0, 4.0, 2.0])
    cand = np.array([1.0, 1.0, 1.5, 1.0, 1.0])
    e0 = paired_effect(ref, cand, n_resamples=2000, seed=0)
    e1 = paired_effect(ref, cand, n_resamples=2000, seed=1)
    assert (e0.ci_low, e0.ci_high) != (e1.ci_low, e1.ci_high)
    # 5 seeds: the exact sign-flip p-value enumerates all patterns, nothing is seeded
    assert e0.p_value == e1.p_value == pytest.approx(4 / 32)
    assert mean_ci(ref, n_resamples=2000, seed=0) != mean_ci(ref, n_resamples=2000, seed=1)


def test_sign_flip_seed_only_matters_for_the_monte_carlo_path():
    # n <= EXACT_MAX_SEEDS: exact enumeration, the seed is unused.
    few = np.random.default_rng(1).normal(0.3, 1.0, 12)
    assert sign_flip_p_value(few, seed=0) == sign_flip_p_value(few, seed=5)
    # n > EXACT_MAX_SEEDS: seeded Monte-Carlo permutation test -> another seed, another estimate.
    many = np.random.default_rng(0).normal(0.3, 1.0, EXACT_MAX_SEEDS + 4)
    a = sign_flip_p_value(many, n_resamples=20_000, seed=3)
    b = sign_flip_p_value(many, n_resamples=20_000, seed=4)
    assert a != b and a == pytest.approx(b, abs=0.02)
