"""Ridge probes from frozen per-robot features to the ten collective quantities.

The probe is fitted in closed form from streamed sufficient statistics, so a 24-episode budget with
tens of thousands of robot rows never has to be held as one design matrix:

* rows: every active robot of every window of the labelled episodes; the row's target is the
  window's common label (the collective state at t+4);
* features are standardised per dimension with the *training rows'* mean and population standard
  deviation; a dimension whose std is below ``STD_FLOOR * max(1, |mean|)`` is constant on the
  training rows and gets coefficient exactly 0; the targets are only centred (the intercept), never scaled;
* the fitted coefficients minimise ``sum_rows ||y - b - x_std W||^2 + alpha ||W||_F^2`` (sum, not
  mean, of squared residuals, as in scikit-learn's ``Ridge``); the intercept is not penalised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

STD_FLOOR = 1e-8


def constant_features(mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """``[D]`` bool: dimensions constant on the rows up to rounding of streamed sums
    (std below ``STD_FLOOR * max(1, |mean|)``)."""
    return std < STD_FLOOR * np.maximum(1.0, np.abs(mean))


@dataclass
class RidgeStats:
    """Additive sufficient statistics of (features, targets) rows, in float64."""

    n: float
    sum_x: np.ndarray  # [D]
    sum_y: np.ndarray  # [Q]
    xtx: np.ndarray  # [D, D]
    xty: np.ndarray  # [D, Q]

    @classmethod
    def zeros(cls, n_features: int, n_targets: int) -> "RidgeStats":
        """Empty statistics for ``n_features`` inputs and ``n_targets`` outputs."""
        return cls(
            n=0.0,
            sum_x=np.zeros(n_features),
            sum_y=np.zeros(n_targets),
            xtx=np.zeros((n_features, n_features)),
            xty=np.zeros((n_features, n_targets)),
        )

    @classmethod
    def from_rows(cls, x: np.ndarray, y: np.ndarray) -> "RidgeStats":
        """Statistics of rows ``x [R, D]`` with targets ``y [R, Q]``."""
        x64 = np.asarray(x, dtype=np.float64)  # [R, D]
        y64 = np.asarray(y, dtype=np.float64)  # [R, Q]
        return cls(
            n=float(x64.shape[0]),
            sum_x=x64.sum(axis=0),
            sum_y=y64.sum(axis=0),
            xtx=x64.T @ x64,
            xty=x64.T @ y64,
        )

    def add(self, other: "RidgeStats") -> None:
        """Accumulate ``other`` into these statistics in place."""
        self.n += other.n
        self.sum_x += other.sum_x
        self.sum_y += other.sum_y
        self.xtx += other.xtx
        self.xty += other.xty

    def copy(self) -> "RidgeStats":
        """A deep copy."""
        return RidgeStats(self.n, self.sum_x.copy(), self.sum_y.copy(), self.xtx.copy(), self.xty.copy())


def window_rows(features: np.ndarray, active: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Training rows of one episode: each active robot's features with its window's label.

    ``features [W, N, D]``, ``active [W, N]`` bool, ``labels [W, Q]`` -> ``x [R, D]``, ``y [R, Q]``.
    """
    w_idx, _ = np.nonzero(active)  # [R] window of each active robot row
    x = features[active]  # [R, D]
    y = labels[w_idx]  # [R, Q]
    return x, y


def episode_stats(features: np.ndarray, active: np.ndarray, labels: np.ndarray) -> RidgeStats:
    """Sufficient statistics of one episode's active-robot rows (see ``window_rows``)."""
    x, y = window_rows(features, active, labels)
    return RidgeStats.from_rows(x, y)


@dataclass(frozen=True)
class RidgeProbe:
    """A fitted linear probe ``y = x @ weight + bias`` in the *original* feature units."""

    weight: np.ndarray  # [D, Q]
    bias: np.ndarray  # [Q]
    feature_mean: np.ndarray  # [D]
    feature_scale: np.ndarray  # [D]
    alpha: float | np.ndarray  # one value, or one per output column (alpha_selection)
    n_rows: int

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Decode ``x [..., D]`` -> ``[..., Q]`` (float64)."""
        return np.asarray(x, dtype=np.float64) @ self.weight + self.bias


def standardised_system(stats: RidgeStats) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                    np.ndarray, np.ndarray]:
    """The ridge's normal equations before the penalty: ``(mean_x [D], mean_y [Q], scale [D],
    constant [D] bool, gram [D, D], rhs [D, Q])``, the Gram matrix of the standardised, centred
    rows and their cross-products with the centred targets, constant features zeroed (module
    docstring). The standardised coefficients at ``alpha`` solve ``(gram + alpha I) c = rhs``."""
    if stats.n < 2:
        raise ValueError("a ridge probe needs at least two training rows")
    n = stats.n
    mean_x = stats.sum_x / n  # [D]
    mean_y = stats.sum_y / n  # [Q]
    centred_xtx = stats.xtx - n * np.outer(mean_x, mean_x)  # [D, D]
    centred_xty = stats.xty - n * np.outer(mean_x, mean_y)  # [D, Q]
    var = np.clip(np.diag(centred_xtx) / n, 0.0, None)  # [D] population variance
    std = np.sqrt(var)
    # Relative floor: a feature constant up to rounding of the streamed sums is dropped exactly.
    constant = constant_features(mean_x, std)  # [D]
    scale = np.where(constant, 1.0, std)  # [D]
    gram = centred_xtx / np.outer(scale, scale)  # [D, D] Gram of standardised, centred rows
    rhs = centred_xty / scale[:, None]  # [D, Q]
    gram[constant, :] = 0.0
    gram[:, constant] = 0.0
    rhs[constant] = 0.0  # -> coefficient exactly 0 for constant features
    if not (np.isfinite(gram).all() and np.isfinite(rhs).all()):
        raise ValueError("ridge probe features or labels contain NaN or inf")
    return mean_x, mean_y, scale, constant, gram, rhs


def solve_ridge(gram: np.ndarray, rhs: np.ndarray, alpha: float) -> np.ndarray:
    """Standardised coefficients ``[D, Q]`` solving ``(gram + alpha I) c = rhs`` (``gram`` is not
    modified)."""
    penalised = gram.copy()
    penalised[np.diag_indices_from(penalised)] += alpha
    # Cholesky: the system is symmetric positive definite for alpha > 0 (finiteness was checked
    # in standardised_system, so scipy's own check -- which dominated the solve time -- is skipped).
    # Rounding on a near-singular Gram can still break the factorisation; least squares is the fallback.
    try:
        factor = scipy.linalg.cho_factor(penalised, check_finite=False)
        return scipy.linalg.cho_solve(factor, rhs, check_finite=False)  # [D, Q]
    except scipy.linalg.LinAlgError:
        return scipy.linalg.lstsq(penalised, rhs, check_finite=False)[0]


def probe_from_coefficients(mean_x: np.ndarray, mean_y: np.ndarray, scale: np.ndarray, coef_std: np.ndarray,
                            alpha: float | np.ndarray, n_rows: float) -> RidgeProbe:
    """The ``RidgeProbe`` in raw feature units of standardised coefficients ``coef_std [D, Q]``, with
    the training rows' ``mean_x [D]``, ``mean_y [Q]`` and feature ``scale [D]``."""
    weight = coef_std / scale[:, None]  # [D, Q] back to raw feature units
    bias = mean_y - mean_x @ weight  # [Q]
    return RidgeProbe(weight=weight, bias=bias, feature_mean=mean_x, feature_scale=scale,
                      alpha=alpha, n_rows=int(n_rows))


def fit_ridge(stats: RidgeStats, alpha: float) -> RidgeProbe:
    """Closed-form ridge on standardised features with an unpenalised intercept (module docstring)."""
    mean_x, mean_y, scale, _, gram, rhs = standardised_system(stats)
    return probe_from_coefficients(mean_x, mean_y, scale, solve_ridge(gram, rhs, alpha), float(alpha), stats.n)
