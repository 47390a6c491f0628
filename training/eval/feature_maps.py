"""Feature maps in front of the ridge probes: the paper's linear probe, or random Fourier features.

``linear`` (the paper's protocol) feeds the frozen features to the ridge probe as they are.
``random_fourier`` is a sensitivity analysis for the probe *family*: it maps every feature row to
``M`` random Fourier features of an RBF kernel (Rahimi & Recht, 2007), so the same closed-form,
streamed ridge becomes an approximate kernel-ridge probe that can read non-linearly encoded
information. The map is fitted per run and feature kind on the label pool's features only (no
label is read): per-dimension standardisation, then the median heuristic for the bandwidth on a
seeded subsample of rows::

    phi(x) = sqrt(2 / M) cos(((x - mean) / std) @ Omega + b),   Omega ~ N(0, 1 / sigma^2),
    b ~ U[0, 2 pi),   sigma^2 = median_{i<j} ||x_i - x_j||^2 / 2   (standardised sample rows),

so that ``phi(x) . phi(y) ~ exp(-||x - y||^2 / (2 sigma^2))``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np
import scipy.spatial.distance

from training.eval.probes import constant_features

PROBE_FEATURES = ("linear", "random_fourier")
SAMPLE_ROWS = 2048  # rows of the bandwidth subsample (2 M pairwise distances)
ROWS_PER_EPISODE = 64  # at most this many rows of each episode enter the subsample


@dataclass(frozen=True)
class RandomFourierMap:
    """``x [..., D] -> phi [..., M]`` float32 (module docstring)."""

    mean: np.ndarray  # [D] float64
    inv_std: np.ndarray  # [D] float64
    omega: np.ndarray  # [D, M] float32, already divided by the bandwidth
    phase: np.ndarray  # [M] float32
    bandwidth: float  # sigma, in standardised units

    @property
    def n_features(self) -> int:
        """M, the number of random features."""
        return int(self.omega.shape[1])

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Map rows ``x [..., D]`` to ``[..., M]`` (float32)."""
        # Centre and scale in float64 (a large mean over a small std would cancel in float32),
        # project in float32 (the GEMM is the cost).
        standard = ((np.asarray(x, dtype=np.float64) - self.mean) * self.inv_std).astype(np.float32)  # [..., D]
        out = standard @ self.omega  # [..., M]
        out += self.phase
        np.cos(out, out=out)
        out *= np.float32(np.sqrt(2.0 / self.n_features))
        return out  # [..., M]


class RandomFourierFitter:
    """Streams feature rows (``add``, e.g. one label-pool episode at a time, in a fixed order) and
    fits a ``RandomFourierMap`` from them (``fit``): mean / std over every row, the median
    heuristic on a seeded subsample, then seeded frequencies and phases (module docstring)."""

    def __init__(self, n_features: int, seed: int) -> None:
        if n_features < 1:
            raise ValueError(f"n_features must be >= 1, got {n_features}")
        self.n_features = n_features
        self.rng = np.random.default_rng(seed)
        self.count = 0
        self.total: np.ndarray | None = None  # [D]
        self.total_sq: np.ndarray | None = None  # [D]
        self.sample: list[np.ndarray] = []

    def add(self, x: np.ndarray) -> None:
        """Accumulate rows ``x [R, D]``."""
        x64 = np.asarray(x, dtype=np.float64)  # [R, D]
        if x64.shape[0] == 0:
            return
        if self.total is None:
            self.total, self.total_sq = np.zeros(x64.shape[1]), np.zeros(x64.shape[1])
        self.count += x64.shape[0]
        self.total += x64.sum(axis=0)
        self.total_sq += np.square(x64).sum(axis=0)
        take = self.rng.choice(x64.shape[0], size=min(ROWS_PER_EPISODE, x64.shape[0]), replace=False)
        self.sample.append(x64[np.sort(take)])

    def fit(self) -> RandomFourierMap:
        """The map of the rows added so far."""
        if self.count < 2:
            raise ValueError("a random Fourier map needs at least two feature rows")
        rng = self.rng
        mean = self.total / self.count  # [D]
        std = np.sqrt(np.clip(self.total_sq / self.count - np.square(mean), 0.0, None))  # [D]
        std = np.where(constant_features(mean, std), 1.0, std)  # a constant dimension is not scaled
        pool = np.concatenate(self.sample)  # [S', D]
        if pool.shape[0] > SAMPLE_ROWS:
            pool = pool[np.sort(rng.choice(pool.shape[0], size=SAMPLE_ROWS, replace=False))]
        median_sq = float(np.median(scipy.spatial.distance.pdist((pool - mean) / std, "sqeuclidean")))
        sigma = float(np.sqrt(max(median_sq, 1e-12) / 2.0))
        omega = rng.standard_normal((mean.shape[0], self.n_features)) / sigma  # [D, M]
        phase = rng.uniform(0.0, 2.0 * np.pi, size=self.n_features)  # [M]
        return RandomFourierMap(mean, 1.0 / std, omega.astype(np.float32), phase.astype(np.float32), sigma)


def fit_random_fourier(rows: Iterable[np.ndarray], n_features: int, seed: int) -> RandomFourierMap:
    """A ``RandomFourierMap`` fitted on an iterable of ``[R_e, D]`` row blocks (``RandomFourierFitter``)."""
    fitter = RandomFourierFitter(n_features, seed)
    for x in rows:
        fitter.add(x)
    return fitter.fit()
