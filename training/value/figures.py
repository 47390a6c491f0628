"""The value study's figure from a ``training.value.study.value_study`` dict.

Left: per scope, each seed's value MSE of both methods, the two dots of one seed joined by a line,
the seed means marked. Right: per scope, each seed's within-context Pearson delta (positive favours
CS-JEPA) and their mean with its bootstrap interval.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from training.eval.figures import EFFECT_COLOUR, METHOD_COLOURS, POOLED_COLOUR, save_figure
from training.eval.labels import METHOD_LABELS

SCOPE_LABELS = {"overall": "Overall", "n8": "N=8", "n16": "N=16", "n32": "Unseen N=32"}
_PAIR_OFFSET = 0.18  # half the x distance between a scope's two methods


def _scope_label(scope: str) -> str:
    return SCOPE_LABELS.get(scope, scope)


def value_figure(study: dict[str, Any], heading: str | None = None) -> Figure:
    """Per-seed value MSE of both methods and per-seed within-context Pearson deltas, per scope."""
    candidate, reference = study["methods"]
    scopes = list(study["scopes"])
    n_seeds = len(study["seeds"])
    x = np.arange(len(scopes), dtype=float)  # [K]
    fig = Figure(figsize=(10.0, 4.6), layout="constrained")
    FigureCanvasAgg(fig)
    ax_mse, ax_r = fig.subplots(1, 2)

    for k, scope in enumerate(scopes):
        mse = study["scopes"][scope]["mse"]
        cs, fr = np.asarray(mse["per_seed"][candidate]), np.asarray(mse["per_seed"][reference])  # [n]
        xs = (x[k] - _PAIR_OFFSET, x[k] + _PAIR_OFFSET)
        for a, b in zip(cs, fr):  # one line per seed: the pairing the test uses
            ax_mse.plot(xs, (a, b), color=EFFECT_COLOUR, lw=0.8, alpha=0.7, zorder=1)
        for method, values, xm in ((candidate, cs, xs[0]), (reference, fr, xs[1])):
            colour = METHOD_COLOURS.get(method, POOLED_COLOUR)
            ax_mse.scatter(np.full(values.shape, xm), values, s=18, color=colour, zorder=2,
                           label=METHOD_LABELS.get(method, method) if k == 0 else None)
            ax_mse.hlines(values.mean(), xm - 0.1, xm + 0.1, color=colour, lw=2.5, zorder=3,
                          label=f"{METHOD_LABELS.get(method, method)} seed mean" if k == 0 else None)
    ax_mse.set_xticks(x, [_scope_label(s) for s in scopes])
    ax_mse.set_ylabel("Value MSE on u (lower is better)")
    ax_mse.set_title(f"Value MSE per seed (n={n_seeds}); lines pair one seed", fontsize=9)
    ax_mse.legend(fontsize=7, frameon=False)

    offsets = np.linspace(-0.25, 0.0, n_seeds) if n_seeds > 1 else np.full(1, -0.12)  # [n] spread seeds apart
    for k, scope in enumerate(scopes):
        effect = study["scopes"][scope]["pearson"]["effect"]
        deltas = np.asarray(effect["deltas"])  # [n]
        ax_r.scatter(x[k] + offsets, deltas, s=18, color=EFFECT_COLOUR, zorder=2,
                     label="seed delta" if k == 0 else None)
        err = [[effect["mean"] - effect["ci_low"]], [effect["ci_high"] - effect["mean"]]]
        ax_r.errorbar([x[k] + 0.2], [effect["mean"]], yerr=err, fmt="D", color=POOLED_COLOUR, capsize=4,
                      zorder=3, label=f"mean, {100 * study['confidence']:g} % bootstrap CI" if k == 0 else None)
        ax_r.annotate(f"{effect['n_favourable']}/{effect['n_seeds']}", (x[k] + 0.2, effect["ci_high"]),
                      textcoords="offset points", xytext=(0, 5), ha="center", fontsize=7)
    ax_r.axhline(0.0, color="black", lw=0.8, ls="--")
    ax_r.set_xticks(x, [_scope_label(s) for s in scopes])
    ax_r.set_xlim(-0.5, len(scopes) - 0.5)
    cs_label, fr_label = METHOD_LABELS.get(candidate, candidate), METHOD_LABELS.get(reference, reference)
    ax_r.set_ylabel(f"Within-context Pearson Δ ({cs_label} − {fr_label})\n> 0 favours {cs_label}")
    ax_r.set_title("Within-context score correlation, paired by seed (k/n: favourable seeds)", fontsize=9)
    ax_r.legend(fontsize=7, frameon=False, loc="best")
    fig.suptitle(heading or f"Action-conditioned value estimation, {n_seeds} paired seeds", fontsize=10)
    return fig


def plot_value(study: dict[str, Any], target: Any, heading: str | None = None) -> Figure:
    """``value_figure`` saved as PNG to ``target`` (a path or a binary handle)."""
    fig = value_figure(study, heading)
    save_figure(fig, target)
    return fig


__all__ = ["SCOPE_LABELS", "plot_value", "value_figure"]
