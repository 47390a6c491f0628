"""What a dataset allows a probe, before any method: persistence, label statistics, criteria.

Everything here reads the true targets of ``training.eval.oracle_data`` only. Errors are kept per
row and family as the draw-averaged, task-balanced per-quantity accuracy terms on fixed scales,
``[K, Q]`` (K budgets; persistence has one "budget"), so each quantity view is a reweighting:
``fixed`` (the paper's scales), ``unit`` (all scales 1: times s_d^2) and ``label_variance``
(divided by the label variance in scale units, the mean of the scored families', as
``EvalConfig.quantity_scaling``; a quantity whose labels do not vary gets weight 0).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import scipy.linalg

from training.eval.endpoints import budget_auc, episode_endpoints, task_balanced_mean

# One implementation of the views for the oracle and swarm-eval (oracle.py imports them from here).
from training.eval.quantity_views import FLAT_VARIANCE, VIEWS  # noqa: F401
from training.eval.quantity_views import accuracy_view_weights as view_weights  # noqa: F401


def persistence_errors(table: Any, family: str, scales: np.ndarray, short: bool) -> np.ndarray:
    """``[1, Q]``: every robot predicts y(t); scored against y(t+4) (or y(t + short horizon)) with
    the probes' endpoint code and task balancing."""
    per_episode, tasks = [], []
    for pos in range(len(table.episodes(family))):
        win = table.windows(family, pos)
        w, n = win.active.shape
        current = win.features["y_t"].astype(np.float64)  # [W, Q]
        decoded = np.broadcast_to(current[:, None, None, :], (w, n, 1, current.shape[-1]))  # [W, N, 1, Q]
        acc, _ = episode_endpoints(decoded, win.active, win.labels_short if short else win.labels, scales)
        per_episode.append(acc)  # [1, Q]
        tasks.append(win.task)
    return task_balanced_mean(np.stack(per_episode), tasks)  # [1, Q]


def label_statistics(table: Any, family: str, eigen_floor: float) -> dict[str, Any]:
    """Per quantity: the within-episode share of the scored labels' variance (pooled over the
    family's episodes; no variance -> 0) and the fraction of frames in which it changes; per true
    target (R, Z), the spectrum summary of its standardised values over the family's windows."""
    labels, groups, changed, steps = [], [], 0, 0
    features: dict[str, list[np.ndarray]] = {}
    for pos in range(len(table.episodes(family))):
        win = table.windows(family, pos)
        valid = win.active.any(axis=1)  # [W] the windows the endpoints keep
        labels.append(win.labels[valid])  # [W_valid, Q]
        groups.append(np.full(int(valid.sum()), pos))
        changed, steps = changed + win.changed, steps + win.steps
        for name in ("R", "Z"):
            if name in win.features:
                features.setdefault(name, []).append(win.features[name][valid])
    y = np.concatenate(labels)  # [W_f, Q]
    group = np.concatenate(groups)  # [W_f]
    total = ((y - y.mean(axis=0)) ** 2).sum(axis=0)  # [Q]
    within = np.zeros_like(total)
    for g in np.unique(group):
        part = y[group == g]
        within += ((part - part.mean(axis=0)) ** 2).sum(axis=0)
    share = np.divide(within, total, out=np.zeros_like(total), where=total > 0)  # [Q]
    return {
        "within_episode_share": share.tolist(),
        "change_fraction": (np.asarray(changed, dtype=np.float64) / max(steps, 1)).tolist(),
        "effective_rank": {name: effective_rank(np.concatenate(parts), eigen_floor)
                           for name, parts in features.items()},
    }


def effective_rank(x: np.ndarray, eigen_floor: float) -> dict[str, Any]:
    """``x [S, D]``: exp of the entropy of the normalised eigenvalues of its correlation matrix, and
    how many eigenvalues are below ``eigen_floor`` times the largest (a constant column is all zero
    after standardisation, so it adds a zero eigenvalue)."""
    x = np.asarray(x, dtype=np.float64)
    std = x.std(axis=0)  # [D]
    constant = std <= 1e-12 * np.maximum(1.0, np.abs(x.mean(axis=0)))
    standard = np.where(constant, 0.0, (x - x.mean(axis=0)) / np.where(constant, 1.0, std))  # [S, D]
    eigenvalues = np.clip(scipy.linalg.eigvalsh(standard.T @ standard / x.shape[0]), 0.0, None)  # [D]
    top = float(eigenvalues.max()) if eigenvalues.size else 0.0
    p = eigenvalues[eigenvalues > 0] / eigenvalues.sum() if top > 0 else np.zeros(0)
    return {"effective_rank": float(np.exp(-(p * np.log(p)).sum())) if p.size else 0.0,
            "n_small_eigenvalues": int((eigenvalues < eigen_floor * top).sum()) if top > 0 else int(x.shape[1]),
            "n_features": int(x.shape[1]), "n_constant_features": int(constant.sum())}


def scaled_variance(table: Any, family: str, scales: np.ndarray) -> np.ndarray:
    """``[Q]``: the variance of the family's scored labels in units of the fixed scales."""
    parts = []
    for pos in range(len(table.episodes(family))):
        win = table.windows(family, pos)
        parts.append(win.labels[win.active.any(axis=1)])
    return (np.concatenate(parts) / scales).var(axis=0)


def reduce_errors(per_quantity: np.ndarray, weights: np.ndarray, auc_weights: Sequence[float]) -> dict[str, Any]:
    """``per_quantity [K, Q]`` -> ``{by_budget [K], auc, per_quantity_auc [Q]}`` in one view."""
    scaled = np.asarray(per_quantity, dtype=np.float64) * weights  # [K, Q]
    by_budget = scaled.mean(axis=1)  # [K]
    return {"by_budget": by_budget.tolist(), "auc": float(budget_auc(by_budget, auc_weights)),
            "per_quantity_auc": budget_auc(scaled, auc_weights).tolist()}


def _ratio(numerator: float, denominator: float) -> float | None:
    """numerator / denominator; None when the denominator is 0 (JSON has no infinity)."""
    return float(numerator / denominator) if denominator > 0 else None


def criteria(cfg: Any, rows: dict[str, Any], stats: dict[str, Any] | None, budgets: Sequence[int]) -> dict[str, Any]:
    """C1, C1b, C2, C3 of one family (``rows``: row -> fixed-view reduction; ``stats``: its label
    statistics, None for the equal-weighted mean). A criterion whose rows were not computed is None."""
    const = rows["constant"]
    out: dict[str, Any] = {}
    for target in ("R", "Z"):
        row = rows.get(f"cv_{target}")
        if row is None:
            out[f"C1_{target}"] = None
            continue
        ratio = _ratio(const["auc"], row["auc"])
        wins = int(sum(p < c for p, c in zip(row["per_quantity_auc"], const["per_quantity_auc"])))
        out[f"C1_{target}"] = {"auc_ratio": ratio, "quantities_beaten": wins,
                               "pass": (ratio is None or ratio >= cfg.c1_ratio) and wins >= cfg.c1_min_quantities}
    for target in ("R", "Z"):
        row = rows.get(f"paper_{target}")
        if row is None:
            out[f"C1b_{target}"] = None
            continue
        at = {int(b): (row["by_budget"][budgets.index(b)], const["by_budget"][budgets.index(b)])
              for b in cfg.c1b_budgets}
        out[f"C1b_{target}"] = {"by_budget": {str(b): {"probe": p, "constant": c, "ratio": _ratio(c, p)}
                                              for b, (p, c) in at.items()},
                                "pass": all(p <= c for p, c in at.values()),
                                "criterion": target == "R"}  # Z's is reported, no criterion
    if stats is not None:
        share = stats["within_episode_share"]
        count = int(sum(s >= cfg.c2_within_share for s in share))
        out["C2"] = {"quantities_within": count, "pass": count >= cfg.c2_min_quantities}
    else:
        out["C2"] = None
    c3 = {key: _ratio(rows[name]["auc"], const["auc"])
          for name, key in (("persistence_t4", "ratio_t4"), ("persistence_t2", "ratio_t2")) if name in rows}
    out["C3"] = None if "ratio_t4" not in c3 else {
        **c3, "pass": c3["ratio_t4"] is not None and c3["ratio_t4"] >= cfg.c3_persistence_share}
    return out
