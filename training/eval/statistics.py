"""Outer-seed inference for paired method contrasts.

For each outer (stage-1 training) seed s the paired effect is
``delta_s = AUC_future-recon(s) - AUC_cs-jepa(s)`` (positive favours CS-JEPA).  We report

* the seed mean of delta,
* a percentile bootstrap 95 % CI of that mean over seeds (``scipy.stats.bootstrap``,
  ``method='percentile'``, 10,000 resamples, explicit ``numpy.random.Generator`` seed),
* the exact two-sided sign-flip p-value of the seed mean: under H0 each delta_s is symmetric about
  zero, so all 2^n sign patterns are equally likely; p = #{patterns with |mean| >= |observed|} / 2^n
  (all patterns enumerated for n <= ``EXACT_MAX_SEEDS``; above that, scipy's paired
  ``permutation_test`` with a seeded Monte-Carlo sample),
* the favourable-seed count #{delta_s > 0}.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import scipy.stats

EXACT_MAX_SEEDS = 40
_TIE_RTOL = 1e-12  # |mean| ties with the observed value count as "at least as extreme"


@dataclass(frozen=True)
class PairedEffect:
    """Summary of one paired contrast over outer seeds."""

    mean: float
    ci_low: float
    ci_high: float
    p_value: float
    n_favourable: int
    n_seeds: int
    deltas: tuple[float, ...]

    def to_dict(self) -> dict:
        """JSON-ready dict."""
        d = asdict(self)
        d["deltas"] = list(self.deltas)
        return d


def sign_flip_p_value(deltas: np.ndarray, *, n_resamples: int = 100_000, seed: int = 0) -> float:
    """Two-sided sign-flip p-value of the mean of paired ``deltas [n]``: exact (all 2^n sign
    patterns) for n <= ``EXACT_MAX_SEEDS``, a seeded Monte-Carlo estimate beyond."""
    deltas = np.asarray(deltas, dtype=np.float64)
    n = deltas.shape[0]
    if n == 0:
        raise ValueError("sign-flip test needs at least one seed")
    observed = abs(deltas.mean())
    if n <= EXACT_MAX_SEEDS:
        return _exact_sign_flip_p(deltas, observed)
    # Paired samples: permuting within pairs is exactly a sign flip of their difference.
    result = scipy.stats.permutation_test(
        (deltas, np.zeros_like(deltas)),
        lambda a, b, axis: np.mean(a - b, axis=axis),
        permutation_type="samples",
        alternative="two-sided",
        n_resamples=n_resamples,
        vectorized=True,
        rng=np.random.default_rng(seed),
    )
    return float(result.pvalue)


def _signed_sums(deltas: np.ndarray) -> np.ndarray:
    """All 2^k signed sums of ``deltas [k]``, built seed by seed (each step doubles the list)."""
    sums = np.zeros(1)
    for d in deltas:
        sums = np.concatenate([sums + d, sums - d])  # [2^(j+1)]
    return sums


def _exact_sign_flip_p(deltas: np.ndarray, observed: float) -> float:
    """Share of the 2^n sign patterns whose |mean| is at least ``observed`` (ties within a relative
    1e-12 count), by meet in the middle: the sorted 2^(n/2) signed sums of the first half are
    searched for each signed sum of the second half, so memory is 2 x 2^(n/2) floats (n = 40:
    2 x 1M) instead of 2^n."""
    n = deltas.shape[0]
    if observed == 0.0:
        return 1.0
    half = n // 2
    first, second = np.sort(_signed_sums(deltas[:half])), _signed_sums(deltas[half:])
    bound = n * observed * (1.0 - _TIE_RTOL)  # |a + b| >= bound <=> |mean| >= observed (within the tie tolerance)
    count = 0
    for chunk in np.array_split(second, max(1, second.size // 65536)):  # bounded temporaries
        count += int((first.size - np.searchsorted(first, bound - chunk, side="left")).sum())  # a + b >= bound
        count += int(np.searchsorted(first, -bound - chunk, side="right").sum())  # a + b <= -bound
    return count / 2.0 ** n


def bootstrap_mean_ci(
    deltas: np.ndarray, *, n_resamples: int = 10_000, confidence: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean over seeds; a single seed gives a degenerate interval."""
    deltas = np.asarray(deltas, dtype=np.float64)
    if deltas.shape[0] == 0:
        raise ValueError("bootstrap needs at least one seed")
    if deltas.shape[0] == 1 or np.ptp(deltas) == 0.0:
        # Every resample has the same mean; scipy refuses degenerate samples.
        value = float(deltas.mean())
        return value, value
    result = scipy.stats.bootstrap(
        (deltas,),
        np.mean,
        n_resamples=n_resamples,
        confidence_level=confidence,
        method="percentile",
        vectorized=True,
        rng=np.random.default_rng(seed),
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def paired_effect(
    reference: np.ndarray,
    candidate: np.ndarray,
    *,
    n_resamples: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> PairedEffect:
    """Effect of ``reference[s] - candidate[s]`` over seeds (both ``[n]``, aligned by seed)."""
    reference = np.asarray(reference, dtype=np.float64)
    candidate = np.asarray(candidate, dtype=np.float64)
    if reference.shape != candidate.shape or reference.ndim != 1:
        raise ValueError("paired effect needs two 1-D arrays of equal length")
    deltas = reference - candidate  # [n]
    low, high = bootstrap_mean_ci(deltas, n_resamples=n_resamples, confidence=confidence, seed=seed)
    return PairedEffect(
        mean=float(deltas.mean()),
        ci_low=low,
        ci_high=high,
        p_value=sign_flip_p_value(deltas, seed=seed),
        n_favourable=int((deltas > 0).sum()),
        n_seeds=int(deltas.shape[0]),
        deltas=tuple(float(d) for d in deltas),
    )


def mean_ci(values: np.ndarray, *, n_resamples: int = 10_000, confidence: float = 0.95,
            seed: int = 0) -> tuple[float, float, float]:
    """``(mean, low, high)`` of per-seed values with a percentile bootstrap CI (learning curves)."""
    values = np.asarray(values, dtype=np.float64)
    low, high = bootstrap_mean_ci(values, n_resamples=n_resamples, confidence=confidence, seed=seed)
    return float(values.mean()), low, high
