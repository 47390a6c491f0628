"""The few lines ``swarm-eval`` prints on stdout when it is done: per probe, the equal-weighted
accuracy and agreement AUC deltas with their intervals and sign-flip p (table.md has the rest)."""
from __future__ import annotations

import math
from typing import Any

# results["effects"] kinds in the order and with the names of table.md's sections.
PROBE_TITLES = {"z": "Z_hat(t+4) probe", "h": "matched h_t probe"}
METRICS = (("acc", "accuracy"), ("agr", "agreement"))


def _number(value: Any) -> str:
    return f"{value:+.6f}" if isinstance(value, (int, float)) and math.isfinite(value) else "n/a"


def _effect(auc: dict) -> str:
    """``+.002095 [+.001860, +.002443] p 0.125`` of one delta."""
    p = auc.get("p_value")
    p_text = f"{p:.4f}" if isinstance(p, (int, float)) and math.isfinite(p) else "n/a"
    return (f"{_number(auc.get('mean'))} [{_number(auc.get('ci_low'))}, {_number(auc.get('ci_high'))}] "
            f"p {p_text}")


def headline_lines(results: dict) -> list[str]:
    """Two lines of header and one per probe kind of ``results`` (``results.json``'s content)."""
    effects = results.get("effects") or {}
    config = results.get("config") or {}
    seeds = len(results.get("pairs") or [])
    confidence = config.get("confidence", 0.95)
    lines = [f"Future-Recon minus CS-JEPA error AUC, equal-weighted over the evaluation families, "
             f"{seeds} paired seed(s), {confidence:.0%} CI, sign-flip p; positive favours CS-JEPA:"]
    width = max([len(title) for title in PROBE_TITLES.values()] + [len(k) for k in effects])
    for kind in [*(k for k in PROBE_TITLES if k in effects), *(k for k in effects if k not in PROBE_TITLES)]:
        parts = []
        for metric, name in METRICS:
            auc = ((effects[kind].get(metric) or {}).get("equal_weighted") or {}).get("auc")
            if auc:
                parts.append(f"{name} {_effect(auc)}")
        lines.append(f"  {PROBE_TITLES.get(kind, kind):{width}s}  " + "; ".join(parts))
    return lines


__all__ = ["headline_lines", "PROBE_TITLES"]
