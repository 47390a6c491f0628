"""Quantity views: how the collective quantities are weighed in the endpoints, as factors on the
fixed-scale per-quantity terms (every score is cached on the fixed scales, so a view reweights
cached scores and reruns no model).

``fixed``: the paper's scales s_d (equation 8; factor 1). ``unit``: every s_d = 1 (E_acc terms
times s_d^2). ``label_variance``: every term divided by the variance of its scored labels
sigma_d^2 (``v_d = sigma_d^2 / s_d^2``, ``training.eval.endpoints.scaled_label_variance``: E_acc
terms times ``1 / v_d``). E_agr terms are in raw units, so they take 1, 1 and ``1 / (v_d s_d^2)``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

VIEWS = ("fixed", "unit", "label_variance")
FLAT_VARIANCE = 1e-12  # scaled label variance at or below this: the quantity does not vary


def view_weights(view: str, scales: np.ndarray, variance: np.ndarray, names: Sequence[str] | None = None,
                 refuse_flat: bool = False) -> dict[str, np.ndarray]:
    """``{"acc": [Q], "agr": [Q]}``: the factors of ``view`` on the fixed-scale E_acc and E_agr terms
    (``variance`` ``[Q]`` in scale units; read by ``label_variance`` only). A quantity whose labels do
    not vary has no label-variance weight: 0, or a ``ValueError`` naming it with ``refuse_flat``."""
    scales = np.asarray(scales, dtype=np.float64)  # [Q]
    variance = np.asarray(variance, dtype=np.float64)  # [Q]
    if variance.shape != scales.shape or variance.ndim != 1:
        raise ValueError(f"need one label variance per scale, got {variance.shape} and {scales.shape}")
    ones = np.ones_like(scales)
    if view == "fixed":
        return {"acc": ones, "agr": ones.copy()}
    if view == "unit":
        return {"acc": scales**2, "agr": ones}
    if view != "label_variance":
        raise ValueError(f"unknown quantity view {view!r} (known: {', '.join(VIEWS)})")
    varies = np.isfinite(variance) & (variance > FLAT_VARIANCE)
    if refuse_flat and not varies.all():
        which = [names[i] if names is not None else str(i) for i in np.flatnonzero(~varies)]
        raise ValueError(f"quantity_scaling label_variance: no label variance for {', '.join(which)}")
    inverse = np.divide(1.0, variance, out=np.zeros_like(variance), where=varies)  # [Q]
    return {"acc": inverse, "agr": inverse / scales**2}


def label_variance_weights(variance_in_scale_units: np.ndarray, scales: np.ndarray,
                           names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """The ``label_variance`` view's factors for ``EvalConfig.quantity_scaling``, which refuses a
    quantity whose scored labels do not vary (``ValueError``) instead of giving it weight 0."""
    return view_weights("label_variance", scales, variance_in_scale_units, names, refuse_flat=True)


def accuracy_view_weights(scales: np.ndarray, variance: np.ndarray) -> dict[str, np.ndarray]:
    """``view -> [Q]``: every view's factors on the fixed-scale E_acc terms (a flat quantity: 0)."""
    return {view: view_weights(view, scales, variance)["acc"] for view in VIEWS}


__all__ = ["VIEWS", "FLAT_VARIANCE", "view_weights", "label_variance_weights", "accuracy_view_weights"]
