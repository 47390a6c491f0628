"""Paired outer-seed statistics of the value study (the paper's Table IV).

Input: per training seed, per method, the endpoints of ``training.value.endpoints.value_endpoints``.
Per scope and metric the delta of each seed is oriented so that a positive delta favours CS-JEPA
(mse and regret: Future-Recon - CS-JEPA; pearson: CS-JEPA - Future-Recon) and summarised by
``training.eval.statistics.paired_effect`` (seed mean, percentile bootstrap CI, exact sign-flip p,
favourable count). For mse the table's "Reduction" is 1 - mean(CS-JEPA) / mean(Future-Recon).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from training.eval.statistics import paired_effect
from training.value.endpoints import SCOPES

METRICS = ("mse", "pearson", "regret")
LOWER_IS_BETTER = {"mse": True, "pearson": False, "regret": True}
"""Per metric: True when the reference minus the candidate favours the candidate."""
CONFIDENCE = 0.95


def _common_seeds(endpoints: Mapping[Any, Mapping[str, Any]], methods: Sequence[str]) -> list[int]:
    """Seeds (ascending) where every method has endpoints."""
    seeds = []
    for key, per_method in endpoints.items():
        try:
            seed = int(key)  # JSON round trips turn seed keys into strings
        except (TypeError, ValueError):
            raise ValueError(f"value study: seed key {key!r} is not an int") from None
        if all(m in per_method for m in methods):
            seeds.append((seed, key))
    if len({s for s, _ in seeds}) != len(seeds):
        raise ValueError("value study: a seed appears twice among the endpoint keys")
    return [key for _, key in sorted(seeds)]


def _common_scopes(endpoints: Mapping[Any, Mapping[str, Any]], keys: list, methods: Sequence[str]) -> list[str]:
    """Scopes every (seed, method) has, in ``SCOPES`` order first."""
    shared = set.intersection(*(set(endpoints[k][m]) for k in keys for m in methods))
    return [s for s in SCOPES if s in shared] + sorted(shared - set(SCOPES))


def _metric_values(endpoints: Mapping, keys: list, method: str, scope: str, metric: str) -> np.ndarray:
    """``metric`` of ``method`` in ``scope`` per seed [n]; a missing or undefined value is an error."""
    values = []
    for key in keys:
        value = endpoints[key][method][scope].get(metric)
        if value is None or not np.isfinite(value):
            raise ValueError(f"value study: seed {key} {method} {scope} has no finite {metric} ({value!r})")
        values.append(float(value))
    return np.asarray(values)


def value_study(
    endpoints: Mapping[Any, Mapping[str, Mapping[str, Mapping[str, Any]]]],
    methods: tuple[str, str] = ("cs-jepa", "future-recon"),
    n_resamples: int = 100_000,
    seed: int = 0,
) -> dict:
    """Table IV's statistics from ``endpoints[seed][method][scope] -> metrics``; ``methods`` is
    (candidate, reference). Only seeds with both methods are used. JSON-ready."""
    if len(methods) != 2 or methods[0] == methods[1]:
        raise ValueError(f"value study needs two distinct methods (candidate, reference), got {methods!r}")
    candidate, reference = methods
    keys = _common_seeds(endpoints, methods)
    if len(keys) < 2:
        raise ValueError(f"value study needs at least 2 seeds with both {candidate} and {reference}, got {len(keys)}")
    scopes = _common_scopes(endpoints, keys, methods)
    if not scopes:
        raise ValueError("value study: no scope is shared by every seed and method")
    out: dict[str, Any] = {
        "methods": list(methods),
        "seeds": [int(k) for k in keys],
        "n_resamples": int(n_resamples),
        "stats_seed": int(seed),
        "confidence": CONFIDENCE,
        "orientation": {m: (f"{reference} - {candidate}" if LOWER_IS_BETTER[m] else f"{candidate} - {reference}")
                        for m in METRICS},
        "scopes": {},
    }
    for scope in scopes:
        block: dict[str, Any] = {"counts": {
            m: {c: [int(endpoints[k][m][scope][c]) for k in keys] for c in ("rows", "groups", "pearson_undefined")
                if all(c in endpoints[k][m][scope] for k in keys)} for m in methods}}
        for metric in METRICS:
            per_seed = {m: _metric_values(endpoints, keys, m, scope, metric) for m in methods}  # [n] each
            first, second = ((per_seed[reference], per_seed[candidate]) if LOWER_IS_BETTER[metric]
                             else (per_seed[candidate], per_seed[reference]))
            effect = paired_effect(first, second, n_resamples=n_resamples, confidence=CONFIDENCE, seed=seed)
            entry = {
                "per_seed": {m: per_seed[m].tolist() for m in methods},
                "mean": {m: float(per_seed[m].mean()) for m in methods},
                "effect": effect.to_dict(),
            }
            if metric == "mse":
                ref_mean = per_seed[reference].mean()
                entry["reduction"] = float(1.0 - per_seed[candidate].mean() / ref_mean) if ref_mean > 0 else None
            block[metric] = entry
        out["scopes"][scope] = block
    return out


__all__ = ["CONFIDENCE", "LOWER_IS_BETTER", "METRICS", "value_study"]
