"""The figures of a ``swarm-eval`` results dict, each one readable without the table.

    python -m training.eval.figures RESULTS_DIR [RESULTS_DIR ...]

re-renders ``learning_curve.png``, ``auc_reduction.png`` and ``seed_effects.png`` of each evaluation
folder from its ``results.json`` (nothing is recomputed). ``*_figure(results, kind)`` build a
``matplotlib.figure.Figure`` (no pyplot state); ``plot_*(results, path, kind)`` also save it.
"""

from __future__ import annotations

import json
import sys
import textwrap
from pathlib import Path
from typing import Any, Callable, Sequence

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.transforms import Bbox
from matplotlib.ticker import MaxNLocator
import numpy as np

from swarm_common.atomic import atomic_write
from swarm_common.cli import OneLineParser, UsageError, run_cli
from swarm_common.one_line import first_line
from training.eval.cohort import CANDIDATE_METHOD as CANDIDATE, METRICS, REFERENCE_METHOD as REFERENCE
from training.eval.labels import FAMILY_LABELS, METHOD_LABELS, p_text
from training.eval.pipeline import preset

PROG = "python -m training.eval.figures"
METHOD_COLOURS = {"cs-jepa": "#1f5fa8", "future-recon": "#e07b1a"}
EFFECT_COLOUR, POOLED_COLOUR = "#8c8c8c", "#3b3b3b"  # contrasts are no method: neither method's colour
SMOKE_COLOUR = "#c00000"
KIND_TITLES = {"z": r"$\hat{Z}(t{+}4)$ probe (1105-D)", "h": r"matched $h_t$ probe (64-D)"}
METRIC_TITLES = {"acc": r"accuracy error $E_{acc}$", "agr": r"agreement error $E_{agr}$"}
PANEL_TITLES = {"acc": r"Accuracy error $E_{acc}$ AUC", "agr": r"Agreement error $E_{agr}$ AUC"}
DPI = 150
_CHAR_WIDTH_EM = 0.56  # DejaVu Sans averages ~0.55 em a character (tests/test_eval_figures.py checks the fit)


def eval_preset(results: dict[str, Any]) -> str | None:
    """The ``--preset`` the evaluation started from: ``results["eval_preset"]``; for results written
    before that field, ``smoke`` when the config is the smoke preset's (seeds aside), else None."""
    if "eval_preset" in results:
        return results["eval_preset"]
    config = results.get("config") or {}
    smoke = {k: v for k, v in preset("smoke").to_dict().items() if k not in ("draw_seed", "stats_seed")}
    if "budgets" in config and all(config.get(k, v) == v for k, v in smoke.items()):  # later fields: defaults
        return "smoke"
    return None


def is_smoke(results: dict[str, Any]) -> bool:
    """True for an evaluation of the smoke preset: a pipeline check, not a result."""
    return eval_preset(results) == "smoke"


def _unit(results: dict[str, Any], metric: str) -> str:
    """What an error AUC of ``metric`` is measured in (equation 8, or its label-variance scaling)."""
    if results["config"].get("quantity_scaling", "fixed") == "label_variance":
        return r"÷ label variance $\sigma_d^2$, dimensionless"
    return r"squared error / $s_d^2$, dimensionless" if metric == "acc" else "raw units², unnormalised"


def _splits(results: dict[str, Any]) -> str:
    """The evaluation families the equal-weighted values average, by display name."""
    return ", ".join(FAMILY_LABELS.get(f, f) for f in results["config"]["families"])


def _interval(results: dict[str, Any]) -> str:
    """What an interval is, e.g. "95 % bootstrap CI over 12 seeds" (a single seed has none)."""
    n_seeds = len(results["pairs"])
    if n_seeds == 1:
        return "no interval (1 seed)"
    return f"{100 * float(results['config']['confidence']):g} % bootstrap CI over {n_seeds} seeds"


def _wrap(text: str, width_in: float, fontsize: float) -> str:
    """``text`` broken into lines that fit ``width_in`` inches at ``fontsize`` points."""
    return "\n".join(textwrap.fill(part, max(20, int(width_in * 72 / (fontsize * _CHAR_WIDTH_EM))))
                     for part in text.split("\n"))


def _frame(fig: Figure, results: dict[str, Any], heading: str, axes: Sequence[Any]) -> None:
    """The title: ``heading``, then the departures from the paper's protocol; for a smoke evaluation
    a red title that says so and a watermark on every panel."""
    smoke = is_smoke(results)
    lines = [heading]
    if smoke:
        lines.insert(0, "SMOKE TEST: the smoke preset checks the pipeline; not a result")
    deviations = results.get("protocol_deviations") or []
    if deviations:
        lines.append("Not the paper's protocol: " + "; ".join(deviations))
    fig.suptitle(_wrap("\n".join(lines), fig.get_figwidth(), 10), fontsize=10,
                 color=SMOKE_COLOUR if smoke else "black")
    if smoke:
        for ax in axes:
            ax.text(0.5, 0.5, "SMOKE", transform=ax.transAxes, ha="center", va="center", rotation=20,
                    fontsize=36, color=SMOKE_COLOUR, alpha=0.15, zorder=10, in_layout=False)  # over bars


def _new_figure(width_in: float, height_in: float) -> Figure:
    """A figure with constrained layout on its own Agg canvas (files only, no pyplot state)."""
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _legend(fig: Figure, handles: list, labels: list[str], title: str | None = None) -> None:
    """One legend for the whole figure, below the panels (it never covers data): in as many columns
    (up to 3) as leave every label at most two lines, each wrapped to its column's width, so no
    label runs off the canvas."""
    for columns in range(min(3, len(handles)), 0, -1):
        width = fig.get_figwidth() / columns - 0.6  # inches of text per column beside its handle
        wrapped = [_wrap(label, width, 8) for label in labels]
        if all(text.count("\n") <= 1 for text in wrapped):
            break
    fig.legend(handles, wrapped, loc="outside lower center", ncols=columns, fontsize=8,
               title=title and _wrap(title, fig.get_figwidth() - 0.4, 8), title_fontsize=8, frameon=False)


def learning_curve_figure(results: dict[str, Any], kind: str = "z") -> Figure:
    """Equal-weighted accuracy error per label budget of both methods (seed mean and interval) and
    the constant probe where the results carry it."""
    budgets = np.asarray(results["config"]["budgets"])  # [K]
    fig = _new_figure(7.0, 5.2)
    ax = fig.add_subplot()
    means = {}
    for method in (CANDIDATE, REFERENCE):  # the legend's order
        curve = results["learning_curves"][kind]["acc"][method]["equal_weighted"]
        means[method] = np.array([c["mean"] for c in curve])  # [K]
        err = np.array([[c["mean"] - c["ci_low"] for c in curve], [c["ci_high"] - c["mean"] for c in curve]])
        ax.errorbar(budgets, means[method], yerr=err, marker="o" if method == CANDIDATE else "s", capsize=3,
                    color=METHOD_COLOURS[method], label=METHOD_LABELS[method],
                    mfc="white" if method == REFERENCE else METHOD_COLOURS[method])
    constant = (results.get("constant_probe") or {}).get("acc")
    if constant is not None:  # the floor: a probe above this line reads nothing from its features
        ax.plot(budgets, constant["equal_weighted"]["by_budget"], ls="--", color="grey", lw=1.0,
                label="Constant probe (label mean)")
    ax.set_xscale("log", base=2)
    ax.set_xticks(budgets, [str(b) for b in budgets])
    ax.minorticks_off()
    ax.margins(x=0.12, y=0.1)  # room for the value labels inside the axes
    ax.set_xlabel(f"Label budget: globally labelled episodes of split '{results['config']['label_split']}' "
                  "(log scale)")
    ax.set_ylabel(f"Equal-weighted {METRIC_TITLES['acc']}\n({_unit(results, 'acc')}; lower is better)")
    ax.set_title(_wrap(f"Equal-weighted over {_splits(results)}", fig.get_figwidth(), 9), fontsize=9)
    handles, labels = ax.get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda i: labels[i] not in METHOD_LABELS.values())  # methods first
    _legend(fig, [handles[i] for i in order], [labels[i] for i in order],
            title=f"Points: seed mean; bars: {_interval(results)}")
    _frame(fig, results, f"Label efficiency of the {KIND_TITLES[kind]}", [ax])
    fig.draw_without_rendering()  # the final layout: labels are placed against where the lines are drawn
    _place_values(ax, [(budget, means[m][k], f"{means[m][k]:.4f}", METHOD_COLOURS[m])
                       for m in (CANDIDATE, REFERENCE) for k, budget in enumerate(budgets)])
    return fig


# Where a value label may sit around its point (offset in points, alignment): beside it first.
_LABEL_SPOTS = (((6, 4), "left", "bottom"), ((6, -4), "left", "top"), ((-6, 4), "right", "bottom"),
                ((-6, -4), "right", "top"), ((0, 9), "center", "bottom"), ((0, -9), "center", "top"),
                ((8, 0), "left", "center"), ((-8, 0), "right", "center"))


def _place_values(ax: Any, items: Sequence[tuple[float, float, str, str]]) -> None:
    """Annotate each ``(x, y, text, colour)`` at the first spot around its point that touches no
    line, marker, whisker or earlier label of ``ax`` (else at the spot that touches the fewest)."""
    renderer = ax.figure.canvas.get_renderer()
    paths, boxes = [], []  # display-space obstacles: drawn lines, and a box round every marker
    for line in ax.lines:
        xy = line.get_transform().transform(line.get_xydata())  # [P, 2]
        if line.get_linestyle() not in ("None", "none", "", " "):
            paths.append(line.get_transform().transform_path(line.get_path()))
        if line.get_marker() not in (None, "None", "none", "", " "):
            half = line.get_markersize() / 72 * ax.figure.dpi / 2
            boxes += [Bbox.from_extents(px - half, py - half, px + half, py + half) for px, py in xy]
    for collection in ax.collections:  # the whiskers
        paths += [collection.get_transform().transform_path(path) for path in collection.get_paths()]
    for x, y, text, colour in items:
        best, best_hits = None, None
        for offset, ha, va in _LABEL_SPOTS:
            label = ax.annotate(text, (x, y), textcoords="offset points", xytext=offset, ha=ha, va=va,
                                fontsize=7, color=colour)
            box = label.get_window_extent(renderer).padded(1)
            hits = sum(path.intersects_bbox(box, filled=False) for path in paths) + sum(
                box.overlaps(other) for other in boxes)
            if best_hits is None or hits < best_hits:
                if best is not None:
                    best[0].remove()
                best, best_hits = (label, box), hits
            else:
                label.remove()
            if hits == 0:
                break
        boxes.append(best[1])


def _reference_mean(results: dict[str, Any], kind: str, metric: str, group: str) -> float:
    """Future-Recon's seed-mean error AUC of ``group`` (the denominator of the relative reduction)."""
    return float(np.mean([results["per_run"][pair[REFERENCE]][kind][metric][group]["auc"]
                          for pair in results["pairs"]]))


def auc_reduction_figure(results: dict[str, Any], kind: str = "z") -> Figure:
    """Relative error-AUC reduction of CS-JEPA vs Future-Recon per evaluation split and
    equal-weighted, accuracy and agreement panels, with the paired delta's interval."""
    groups = list(results["config"]["families"]) + ["equal_weighted"]
    x = np.append(np.arange(len(groups) - 1, dtype=float), len(groups) - 0.6)  # a gap before the pooled bar
    fig = _new_figure(9.6, 4.8)
    axes = fig.subplots(1, 2)
    for ax, metric in zip(axes, METRICS):
        for i, group in enumerate(groups):
            value = results["relative_auc_reduction_pct"][kind][metric][group]
            colour = POOLED_COLOUR if group == "equal_weighted" else EFFECT_COLOUR
            if value is None:  # the reference AUC is zero: no relative value (null in results.json)
                ax.annotate("n/a", (x[i], 0.0), textcoords="offset points", xytext=(0, 3), ha="center",
                            va="bottom", fontsize=8)
                continue
            effect = results["effects"][kind][metric][group]["auc"]
            scale = 100.0 / _reference_mean(results, kind, metric, group)  # delta -> % of Future-Recon
            low, high = effect["ci_low"] * scale, effect["ci_high"] * scale
            ax.bar(x[i], value, width=0.7, color=colour)
            ax.errorbar(x[i], value, yerr=[[max(value - low, 0.0)], [max(high - value, 0.0)]], fmt="none",
                        ecolor="black", capsize=4, lw=1.0)
            end, offset, va = (max(high, value), 3, "bottom") if value >= 0 else (min(low, value), -3, "top")
            ax.annotate(f"{value:+.1f} %", (x[i], end), textcoords="offset points", xytext=(0, offset),
                        ha="center", va=va, fontsize=8)
        ax.axhline(0.0, color="black", lw=0.8)
        ax.margins(y=0.2)  # room for the value labels inside the axes
        ax.set_xticks(x, [FAMILY_LABELS.get(g, g).replace(" ", "\n").replace("-", "-\n") for g in groups])
        ax.set_title(PANEL_TITLES[metric], fontsize=10)
        ax.set_xlabel("Evaluation split")
        ax.set_ylabel("Error-AUC reduction vs. Future-Recon (%)")
    handles = [Patch(color=EFFECT_COLOUR), Patch(color=POOLED_COLOUR),
               Line2D([], [], color="black", marker="|", markersize=10, lw=1.0)]
    labels = ["Evaluation split: reduction of the seed means", "Equal-weighted over the splits",
              f"Whisker: {_interval(results)} of the paired Δ, ÷ Future-Recon mean" if len(results["pairs"]) > 1
              else "No whisker: 1 seed gives no interval"]
    _legend(fig, handles, labels)
    _frame(fig, results, f"Relative error-AUC reduction of CS-JEPA vs. Future-Recon, {KIND_TITLES[kind]}\n"
           "100 × (Future-Recon − CS-JEPA) / Future-Recon mean AUC; > 0: CS-JEPA has the lower error",
           axes)
    return fig


def seed_effects_figure(results: dict[str, Any], kind: str = "z") -> Figure:
    """Each outer seed's paired equal-weighted AUC delta (one row per seed) under the seed mean
    with its interval, accuracy and agreement panels."""
    seeds = [pair["seed"] for pair in results["pairs"]]
    rows = np.arange(len(seeds)) + 1.5  # seed rows below the mean's row at 0
    fig = _new_figure(9.6, 3.4 + 0.16 * len(seeds))
    axes = fig.subplots(1, 2, sharey=True)
    for ax, metric in zip(axes, METRICS):
        effect = results["effects"][kind][metric]["equal_weighted"]["auc"]
        deltas = np.asarray(effect["deltas"])  # [S], in the order of results["pairs"]
        ax.scatter(deltas, rows, color=EFFECT_COLOUR, s=20, zorder=3, label="One outer seed: paired Δ of its two runs")
        ax.errorbar([effect["mean"]], [0.0], xerr=[[effect["mean"] - effect["ci_low"]],
                                                   [effect["ci_high"] - effect["mean"]]],
                    fmt="D", color="black", mfc="white", capsize=4, zorder=3,
                    label=f"Seed mean, {_interval(results)}")
        ax.axvline(0.0, color="grey", ls="--", lw=0.8, label="Δ = 0: no difference")
        ax.xaxis.set_major_locator(MaxNLocator(5))  # wide negative ranges otherwise crowd the labels
        ax.tick_params(axis="x", labelsize=8)
        ax.set_title(f"{PANEL_TITLES[metric]}\n"
                     f"mean Δ = {effect['mean']:.3g} [{effect['ci_low']:.3g}, {effect['ci_high']:.3g}]\n"
                     f"{effect['n_favourable']}/{effect['n_seeds']} seeds favour CS-JEPA; "
                     f"sign-flip p = {p_text(effect['p_value'])}", fontsize=9)
        ax.set_xlabel(f"Δ AUC = Future-Recon − CS-JEPA ({_unit(results, metric)})\n> 0 favours CS-JEPA",
                      fontsize=8)
    every = max(1, -(-len(seeds) // 24))  # at most ~24 seed labels
    axes[0].set_ylabel("Outer seed (stage-1 training)")
    axes[0].set_yticks([0.0, *rows[::every]], ["mean", *(f"seed {s}" for s in seeds[::every])], fontsize=8)
    axes[0].set_ylim(rows[-1] + 0.8, -0.8)  # the mean on top, seeds in order below
    handles, labels = axes[0].get_legend_handles_labels()
    _legend(fig, handles, labels)
    _frame(fig, results, f"Paired per-seed effect, {KIND_TITLES[kind]}, equal-weighted over {_splits(results)}",
           axes)
    return fig


FIGURES: dict[str, Callable[[dict[str, Any], str], Figure]] = {
    "learning_curve.png": learning_curve_figure,
    "auc_reduction.png": auc_reduction_figure,
    "seed_effects.png": seed_effects_figure,
}
"""File name -> the function that draws it."""


def save_figure(fig: Figure, target: Any) -> None:
    """Write ``fig`` as a PNG to a path or binary handle (tight box: nothing at an edge is cut)."""
    fig.savefig(target, format="png", dpi=DPI, bbox_inches="tight", pad_inches=0.08)


def plot_learning_curve(results: dict[str, Any], path: Path, kind: str = "z") -> Figure:
    """Draw and save ``learning_curve_figure``; returns the figure."""
    fig = learning_curve_figure(results, kind)
    save_figure(fig, path)
    return fig


def plot_auc_reduction(results: dict[str, Any], path: Path, kind: str = "z") -> Figure:
    """Draw and save ``auc_reduction_figure``; returns the figure."""
    fig = auc_reduction_figure(results, kind)
    save_figure(fig, path)
    return fig


def plot_seed_effects(results: dict[str, Any], path: Path, kind: str = "z") -> Figure:
    """Draw and save ``seed_effects_figure``; returns the figure."""
    fig = seed_effects_figure(results, kind)
    save_figure(fig, path)
    return fig


def rerender(folder: Path) -> list[Path]:
    """Re-render the figures of the evaluation folder ``folder`` from its ``results.json`` (each
    written atomically); ``UsageError`` if it holds no readable results."""
    source = folder / "results.json"
    try:
        results = json.loads(source.read_text())
    except (OSError, ValueError) as exc:
        raise UsageError(f"{PROG}: error: cannot read {source}: {first_line(str(exc))}") from None
    written = []
    for name, draw in FIGURES.items():
        try:
            fig = draw(results, "z")
        except (KeyError, TypeError, IndexError, ValueError) as exc:
            raise UsageError(f"{PROG}: error: {source} is not a swarm-eval results.json "
                             f"({type(exc).__name__}: {first_line(str(exc))})") from None
        atomic_write(folder / name, lambda handle, fig=fig: save_figure(fig, handle))
        written.append(folder / name)
    return written


def run(argv: Sequence[str] | None) -> int:
    """Parse ``argv`` and re-render every named folder's figures."""
    parser = OneLineParser(prog=PROG, description="re-render the figures of swarm-eval output folders")
    parser.add_argument("folders", nargs="+", help="evaluation folders (each holding results.json)")
    args = parser.parse_args(argv)
    for folder in args.folders:
        for path in rerender(Path(folder)):
            print(f"wrote {path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (returns the exit code)."""
    return run_cli(PROG, run, argv)


if __name__ == "__main__":
    sys.exit(main())
