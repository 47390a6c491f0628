"""Figures of the fault matrix: composite utility per condition and swarm size for every controller
(each outer seed's mean over the cell's episodes as a dot, the seed mean with its percentile
bootstrap interval), and one trajectory picture per controller of the same episode
(``python -m swarm_runtime.replay`` on the trajectory runs)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from training.eval.figures import METHOD_COLOURS, POOLED_COLOUR, save_figure
from training.eval.labels import METHOD_LABELS
from training.eval.statistics import mean_ci
from training.faults.study import seed_means

CONTROLLER_COLOURS = {**METHOD_COLOURS, "nominal": "#7f7f7f"}
_WIDTH = 0.7  # share of a condition's x slot the controllers spread over
REPLAY_MODULE = "swarm_runtime.replay"


def label(controller: str) -> str:
    return METHOD_LABELS.get(controller, controller.capitalize())


def utility_figure(rows: Sequence[Mapping[str, Any]], seeds: Sequence[int], controllers: Sequence[str],
                   n_resamples: int, stats_seed: int, heading: str) -> Figure:
    """One panel per swarm size: per condition, each controller's seed dots and mean [CI]."""
    sizes = sorted({int(r["robots"]) for r in rows})
    conditions = list(dict.fromkeys(r["condition"] for r in rows))
    fig = Figure(figsize=(4.2 * len(sizes) + 0.6, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_1d(fig.subplots(1, len(sizes), sharey=True))
    offsets = (np.linspace(-_WIDTH / 2, _WIDTH / 2, len(controllers)) if len(controllers) > 1
               else np.zeros(1))  # [C]
    for ax, n in zip(axes, sizes):
        for k, condition in enumerate(conditions):
            for j, controller in enumerate(controllers):
                values = seed_means(rows, controller, seeds, "utility", {"robots": n, "condition": condition})  # [S]
                colour = CONTROLLER_COLOURS.get(controller, POOLED_COLOUR)
                x = k + offsets[j]
                jitter = np.linspace(-0.04, 0.04, len(values)) if len(set(values.tolist())) > 1 else np.zeros(1)
                shown = values if jitter.size == len(values) else values[:1]
                ax.scatter(x + jitter - 0.06, shown, s=10, color=colour, alpha=0.6, zorder=2)
                mean, low, high = mean_ci(values, n_resamples=n_resamples, seed=stats_seed)
                ax.errorbar([x + 0.06], [mean], yerr=[[mean - low], [high - mean]], fmt="D", ms=4, color=colour,
                            capsize=3, zorder=3, label=label(controller) if k == 0 else None)
        ax.set_xticks(np.arange(len(conditions)), conditions)
        ax.set_title(f"N = {n}", fontsize=9)
        ax.grid(axis="y", lw=0.3, alpha=0.5)
    axes[0].set_ylabel("Composite utility (episode mean; higher is better)")
    axes[0].legend(fontsize=7, frameon=False, loc="best")
    fig.suptitle(heading, fontsize=10)
    return fig


def plot_utility(rows, seeds, controllers, n_resamples: int, stats_seed: int, target: Any, heading: str) -> None:
    """``utility_figure`` saved as PNG to ``target`` (a path or a binary handle)."""
    save_figure(utility_figure(rows, seeds, controllers, n_resamples, stats_seed, heading), target)


def replay_trajectory(run: Path, out: Path) -> str | None:
    """The trajectory picture of the run's episode 0 (swarm_runtime.replay in a child process);
    None, or the replay's last line when it failed."""
    proc = subprocess.run([sys.executable, "-m", REPLAY_MODULE, str(run), "--out", str(out), "--episode", "0"],
                          capture_output=True, text=True, check=False)
    if proc.returncode == 0 and out.is_file():
        return None
    return (proc.stderr.strip() or proc.stdout.strip() or "replay failed").splitlines()[-1]


__all__ = ["CONTROLLER_COLOURS", "plot_utility", "replay_trajectory", "utility_figure"]
