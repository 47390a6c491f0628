"""Ridge alpha chosen per quantity by episode-grouped cross-validation on the labelled episodes.

A sensitivity analysis of the paper's fixed alpha (``EvalConfig.ridge_alpha_grid``). For one
(feature kind, budget, draw) probe, the labelled episodes are split into ``cv_folds`` folds by
their position in the draw's stratified order (position mod folds; the budgets are prefixes of
that order, so an episode keeps its fold at every budget). Each fold is held out once; a ridge
fitted on the other folds predicts its rows, and every quantity takes the alpha of the grid with
the smallest held-out squared error summed over the folds. Grouping by episode matters: the rows
of one episode (every robot of every window) are strongly correlated, so row-wise folds would
reward over-fitting. No scored family and no row outside the budget's episodes is read.

Multi-output ridge is one independent ridge per output column that shares the Gram matrix, so an
alpha per quantity costs no more than one alpha for all. Everything is computed from the additive
sufficient statistics (``RidgeStats``) of the folds: one eigendecomposition of the training
folds' standardised Gram matrix serves every alpha of the grid.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import scipy.linalg

from training.eval.probes import RidgeProbe, RidgeStats, probe_from_coefficients, solve_ridge, standardised_system


def fold_of(order: Sequence[int], n_folds: int) -> dict[int, int]:
    """Episode index -> fold: its position in the draw's ``order`` modulo ``n_folds``."""
    return {int(episode): position % n_folds for position, episode in enumerate(order)}


def heldout_errors(train: RidgeStats, held: RidgeStats, alphas: Sequence[float]) -> np.ndarray:
    """``[A, Q]``: squared error over ``held``'s rows of the ridge fitted on ``train`` at each alpha,
    less a term that does not depend on alpha (the held-out rows' sum of (y - mean_y_train)^2,
    which the statistics do not carry). Differences along the alpha axis are exact."""
    mean_x, mean_y, scale, constant, gram, rhs = standardised_system(train)
    eigenvalues, vectors = scipy.linalg.eigh(gram, check_finite=False)  # gram = V diag(l) V^T
    n = held.n
    # Held-out cross-products in the training standardisation: sum (x - mu)(x - mu)^T / s s^T and
    # sum (x - mu)(y - m)^T / s, from the held-out fold's sums (no row is read again).
    xx = (held.xtx - np.outer(held.sum_x, mean_x) - np.outer(mean_x, held.sum_x)
          + n * np.outer(mean_x, mean_x)) / np.outer(scale, scale)  # [D, D]
    xy = (held.xty - np.outer(held.sum_x, mean_y) - np.outer(mean_x, held.sum_y)
          + n * np.outer(mean_x, mean_y)) / scale[:, None]  # [D, Q]
    xx[constant, :] = 0.0  # the probe gives constant features coefficient 0
    xx[:, constant] = 0.0
    xy[constant] = 0.0
    projected_rhs = vectors.T @ rhs  # [D, Q]
    projected_xx = vectors.T @ xx @ vectors  # [D, D]
    projected_xy = vectors.T @ xy  # [D, Q]
    errors = np.empty((len(alphas), rhs.shape[1]))
    for a, alpha in enumerate(alphas):
        coef = projected_rhs / (np.clip(eigenvalues, 0.0, None) + alpha)[:, None]  # [D, Q], eigenbasis
        # sum_rows (u - x c)^2 = sum u^2 - 2 c^T (X^T u) + c^T (X^T X) c, per column q
        errors[a] = (coef * (projected_xx @ coef)).sum(axis=0) - 2.0 * (coef * projected_xy).sum(axis=0)
    return errors


def select_alphas(fold_stats: Sequence[RidgeStats], alphas: Sequence[float]) -> np.ndarray:
    """``[Q]``: per quantity, the alpha of ``alphas`` with the smallest held-out error summed over
    the folds (each fold held out once, the others summed; the first of equal errors). A fold
    without rows is left out; fewer than two folds with rows is a ``ValueError``."""
    folds = [s for s in fold_stats if s.n > 0]
    if len(folds) < 2:
        raise ValueError("cross-validating the ridge alpha needs at least two folds with rows")
    total = None
    for f, held in enumerate(folds):
        train = RidgeStats.zeros(held.sum_x.shape[0], held.sum_y.shape[0])
        for g, other in enumerate(folds):
            if g != f:
                train.add(other)
        errors = heldout_errors(train, held, alphas)  # [A, Q]
        total = errors if total is None else total + errors
    return np.asarray(alphas, dtype=np.float64)[np.argmin(total, axis=0)]  # [Q]


def fit_ridge_per_quantity(stats: RidgeStats, alphas: np.ndarray) -> RidgeProbe:
    """``fit_ridge`` with its own alpha per output column (``alphas [Q]``): the normal equations are
    built once, and each distinct alpha solves only its own columns (columns are independent ridges)."""
    alphas = np.asarray(alphas, dtype=np.float64)
    mean_x, mean_y, scale, _, gram, rhs = standardised_system(stats)
    coef_std = np.zeros_like(rhs)  # [D, Q]
    for alpha in np.unique(alphas):
        columns = alphas == alpha
        coef_std[:, columns] = solve_ridge(gram, rhs[:, columns], float(alpha))
    return probe_from_coefficients(mean_x, mean_y, scale, coef_std, alphas.copy(), stats.n)
