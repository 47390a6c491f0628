"""Accuracy and agreement endpoints (paper equation 8) and their reductions.

For a window with active robots i = 1..N, decoded predictions yhat^i [10], common target y [10] and
fixed physical scales s [10]:

    E_acc = 1/(10 N) sum_i sum_d ((yhat^i_d - y_d) / s_d)^2
    E_agr = 1/(10 N) sum_i sum_d (yhat^i_d - ybar_d)^2,     ybar = 1/N sum_i yhat^i

Inactive robots never enter.  Window values are averaged to an episode value, episode values to a
per-task mean, and the task means are averaged with equal weight (so large swarms and long episodes
get no extra weight).  The per-quantity breakdown is the same formula without the mean over d.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from training.eval.quantity_views import label_variance_weights  # noqa: F401 (its former home)


def window_endpoints(
    decoded: np.ndarray, active: np.ndarray, labels: np.ndarray, scales: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-window, per-quantity endpoints of decoded robot predictions.

    ``decoded [W, N, ..., Q]`` (extra axes, e.g. one per probe, are carried along), ``active [W, N]``
    bool, ``labels [W, Q]``, ``scales [Q]``.  Returns ``(acc [W, ..., Q], agr [W, ..., Q],
    valid [W])`` where ``valid`` marks windows with at least one active robot; the overall window
    value is the mean over the last axis.
    """
    decoded = np.asarray(decoded, dtype=np.float64)
    w, n = active.shape
    extra = decoded.ndim - 3
    mask = active.reshape((w, n) + (1,) * (extra + 1)).astype(np.float64)  # [W, N, 1.., 1]
    count = active.sum(axis=1).astype(np.float64)  # [W]
    valid = count > 0
    denom = np.maximum(count, 1.0).reshape((w,) + (1,) * (extra + 1))  # [W, 1.., 1]
    target = labels.reshape((w, 1) + (1,) * extra + (labels.shape[-1],))  # [W, 1, 1.., Q]
    err = ((decoded - target) / scales) ** 2  # [W, N, ..., Q]
    acc = (err * mask).sum(axis=1) / denom  # [W, ..., Q]
    centroid = (decoded * mask).sum(axis=1, keepdims=True) / denom[:, None]  # [W, 1, ..., Q]
    agr = (((decoded - centroid) ** 2) * mask).sum(axis=1) / denom  # [W, ..., Q]
    return acc, agr, valid


def episode_endpoints(
    decoded: np.ndarray, active: np.ndarray, labels: np.ndarray, scales: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Episode value = mean over valid windows: ``(acc [..., Q], agr [..., Q])`` per quantity."""
    acc, agr, valid = window_endpoints(decoded, active, labels, scales)
    if not valid.any():
        raise ValueError("episode has no window with an active robot")
    return acc[valid].mean(axis=0), agr[valid].mean(axis=0)


def task_balanced_mean(values: np.ndarray, tasks: Sequence[str]) -> np.ndarray:
    """Mean over tasks of the per-task mean over episodes; ``values [E, ...]`` -> ``[...]``."""
    values = np.asarray(values, dtype=np.float64)
    tasks = np.asarray([str(t) for t in tasks])
    if values.shape[0] != tasks.shape[0] or values.shape[0] == 0:
        raise ValueError("need one task per episode and at least one episode")
    per_task = [values[tasks == task].mean(axis=0) for task in sorted(set(tasks.tolist()))]
    return np.mean(per_task, axis=0)


def scaled_label_variance(labels: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """Variance of each quantity in units of its fixed scale, ``labels [W, Q]`` -> ``[Q]``.

    E_acc weighs a quantity by 1 / s_d^2, so a quantity whose labels spread widely in scale units
    can dominate both methods' errors (and any difference between them): this is that weight's
    effect on the data, reported next to the per-quantity deltas."""
    labels = np.asarray(labels, dtype=np.float64)
    if labels.ndim != 2 or labels.shape[0] == 0:
        raise ValueError(f"need labels [W, Q] with W > 0, got shape {labels.shape}")
    return (labels / np.asarray(scales, dtype=np.float64)).var(axis=0)


def log_budget_weights(budgets: Sequence[int]) -> tuple[float, ...]:
    """AUC weights of the log-budget-span-normalised trapezoid: on x = log(budget), each gap
    x_{k+1} - x_k gives half its width to both ends, divided by the span. Gaps are taken as
    log(b_{k+1} / b_k) and the span as their sum, so budgets with equal ratios (6 / 12 / 24,
    2 / 4 / 8) give exactly (0.25, 0.5, 0.25). One budget: weight 1."""
    if len(budgets) == 1:
        return (1.0,)
    gaps = [math.log(hi / lo) for lo, hi in zip(budgets[:-1], budgets[1:])]
    span = sum(gaps)
    weights = [0.0] * len(budgets)
    for k, gap in enumerate(gaps):
        weights[k] += gap / 2 / span
        weights[k + 1] += gap / 2 / span
    return tuple(weights)


BUDGET_AUC_WEIGHTS = log_budget_weights((6, 12, 24))  # (0.25, 0.5, 0.25), the paper's budgets


def budget_auc(errors_by_budget: np.ndarray, weights: Sequence[float] = BUDGET_AUC_WEIGHTS) -> np.ndarray:
    """AUC = sum_k w_k E_k over the budget axis (axis 0): ``[K, ...]`` -> ``[...]``."""
    errors_by_budget = np.asarray(errors_by_budget, dtype=np.float64)
    weights = np.asarray(weights, dtype=np.float64)
    if errors_by_budget.shape[0] != weights.shape[0]:
        raise ValueError(f"{errors_by_budget.shape[0]} budgets but {weights.shape[0]} AUC weights")
    return np.tensordot(weights, errors_by_budget, axes=(0, 0))
