"""Markdown table (layout of the paper's Table III) from a results dict, and ``write_reports``:
the table and the figures (``training.eval.figures``) of one evaluation."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from training.eval.figures import plot_auc_reduction, plot_learning_curve, plot_seed_effects
from training.eval.labels import FAMILY_LABELS, KIND_LABELS, METHOD_LABELS, p_text
from training.eval.statistics import EXACT_MAX_SEEDS

__all__ = ["FAMILY_LABELS", "KIND_LABELS", "METHOD_LABELS", "p_text", "effect_cell", "effects_table",
           "curve_table", "constant_table", "quantity_table", "alpha_table", "view_table", "views_section",
           "markdown_report",
           "REPORT_FILES", "write_reports", "plot_learning_curve", "plot_auc_reduction", "plot_seed_effects"]


def _num(x: float) -> str:
    """Paper style: six decimals, no leading zero (.001568, -.000279)."""
    text = f"{x:.6f}"
    return text.replace("0.", ".", 1) if abs(x) < 1 else text


def effect_cell(effect: dict[str, Any]) -> str:
    """``mean [low, high]`` of a paired effect, paper style."""
    return f"{_num(effect['mean'])} [{_num(effect['ci_low'])}, {_num(effect['ci_high'])}]"


def _ci_label(results: dict[str, Any]) -> str:
    """Column label of the intervals, e.g. "95% CI", from the configured confidence."""
    return f"{float(results['config']['confidence']):.0%} CI"


def effects_table(results: dict[str, Any], kind: str) -> str:
    """One Table-III block: per family, accuracy and agreement delta [CI], favourable seeds, p."""
    effects = results["effects"][kind]
    ci = _ci_label(results)
    lines = [
        f"| Split | Accuracy Δ [{ci}] | Agreement Δ [{ci}] | Fav. seeds (acc / agr) | p (acc / agr) |",
        "|---|---|---|---|---|",
    ]
    for family in list(results["config"]["families"]) + ["equal_weighted"]:
        acc, agr = effects["acc"][family]["auc"], effects["agr"][family]["auc"]
        lines.append(
            f"| {FAMILY_LABELS.get(family, family)} | {effect_cell(acc)} | {effect_cell(agr)} | "
            f"{acc['n_favourable']}/{acc['n_seeds']} / {agr['n_favourable']}/{agr['n_seeds']} | "
            f"{p_text(acc['p_value'])} / {p_text(agr['p_value'])} |"
        )
    return "\n".join(lines)


def curve_table(results: dict[str, Any], kind: str) -> str:
    """Absolute equal-weighted accuracy error per budget and method (mean [CI] over seeds)."""
    curves = results["learning_curves"][kind]["acc"]
    budgets = results["config"]["budgets"]
    lines = ["| Method | " + " | ".join(f"E_acc at {b} labels" for b in budgets) + " |",
             "|---|" + "---|" * len(budgets)]
    for method in ("cs-jepa", "future-recon"):
        cells = [f"{_num(c['mean'])} [{_num(c['ci_low'])}, {_num(c['ci_high'])}]"
                 for c in curves[method]["equal_weighted"]]
        lines.append(f"| {METHOD_LABELS[method]} | " + " | ".join(cells) + " |")
    constant = (results.get("constant_probe") or {}).get("acc")
    if constant is not None:  # one value per budget: it depends on no run, so it has no seed interval
        cells = [_num(v) for v in constant["equal_weighted"]["by_budget"]]
        lines.append("| Constant probe (label mean) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _method_mean(results: dict[str, Any], kind: str, method: str, field: str) -> np.ndarray:
    """Mean over the seeds of ``method``'s equal-weighted accuracy ``field`` (``auc`` or
    ``per_quantity_auc``)."""
    runs = [pair[method] for pair in results["pairs"]]
    return np.mean([np.asarray(results["per_run"][r][kind]["acc"]["equal_weighted"][field]) for r in runs], axis=0)


def constant_table(results: dict[str, Any], kind: str) -> str:
    """Equal-weighted accuracy AUC per quantity of both methods (seed means) next to the constant
    probe's, and their ratio to it: below 1 the probe reads something from its features."""
    names = results.get("quantity_names") or [f"quantity {i}" for i in range(len(
        results["constant_probe"]["acc"]["equal_weighted"]["per_quantity_auc"]))]
    constant = results["constant_probe"]["acc"]["equal_weighted"]
    methods = ("cs-jepa", "future-recon")
    rows = [(name, [_method_mean(results, kind, m, "per_quantity_auc")[q] for m in methods],
             constant["per_quantity_auc"][q]) for q, name in enumerate(names)]
    rows.append(("all (E_acc AUC)", [float(_method_mean(results, kind, m, "auc")) for m in methods], constant["auc"]))
    lines = ["| Quantity | CS-JEPA | Future-Recon | Constant | CS-JEPA / constant | Future-Recon / constant |",
             "|---|---|---|---|---|---|"]
    for name, (cs, fr), floor in rows:
        ratios = [f"{value / floor:.2f}" if floor > 1e-12 else "-" for value in (cs, fr)]
        lines.append(f"| {name} | {_num(cs)} | {_num(fr)} | {_num(floor)} | {ratios[0]} | {ratios[1]} |")
    return "\n".join(lines)


def quantity_table(results: dict[str, Any], kind: str) -> str:
    """Equal-weighted accuracy and agreement delta per collective quantity, with each quantity's
    share of the accuracy delta (E_acc averages the quantities, so the shares add up to 100 %; left
    out, as "-", when the delta's interval covers zero: shares of a delta that may be zero say
    nothing and run to hundreds of percent) and,
    where the results carry it, the label variance in scale units (its weight in E_acc)."""
    effects = results["effects"][kind]
    acc_rows = effects["acc"]["equal_weighted"]["per_quantity_auc"]
    agr_rows = effects["agr"]["equal_weighted"]["per_quantity_auc"]
    names = results.get("quantity_names") or [f"quantity {i}" for i in range(len(acc_rows))]
    spread = (results.get("label_variance_in_scale_units") or {}).get("equal_weighted")
    overall = effects["acc"]["equal_weighted"]["auc"]
    total = overall["mean"] * len(acc_rows)
    shared = abs(total) > 1e-12 and not overall["ci_low"] <= 0.0 <= overall["ci_high"]
    ci = _ci_label(results)
    header = f"| Quantity | Accuracy Δ [{ci}] | Fav. seeds | Share of accuracy Δ | Agreement Δ [{ci}] | Fav. seeds |"
    rule = "|---|---|---|---|---|---|"
    if spread is not None:
        header, rule = header + " Label var / scale² (share) |", rule + "---|"
    lines = [header, rule]
    for q, (name, acc, agr) in enumerate(zip(names, acc_rows, agr_rows)):
        share = f"{100 * acc['mean'] / total:.0f} %" if shared else "-"
        line = (f"| {name} | {effect_cell(acc)} | {acc['n_favourable']}/{acc['n_seeds']} | {share} | "
                f"{effect_cell(agr)} | {agr['n_favourable']}/{agr['n_seeds']} |")
        if spread is not None:
            line += f" {spread[q]:.4f} ({100 * spread[q] / sum(spread):.0f} %) |"
        lines.append(line)
    return "\n".join(lines)


def alpha_table(results: dict[str, Any], kind: str) -> str:
    """The ridge alpha each quantity's probes chose by cross-validation: per method and budget, the
    lower median over the draws and seeds, so a grid value (``results["selected_ridge_alpha"]``)."""
    budgets = results["config"]["budgets"]
    names = results.get("quantity_names") or [f"quantity {i}" for i in range(len(
        next(iter(results["selected_ridge_alpha"].values()))[kind][0][0]))]
    methods = ("cs-jepa", "future-recon")
    chosen = {m: np.stack([np.asarray(results["selected_ridge_alpha"][pair[m]][kind]) for pair in results["pairs"]])
              for m in methods}  # [S, K, Dr, Q]
    header = "| Quantity | " + " | ".join(f"{METHOD_LABELS[m]}, {b} labels" for m in methods for b in budgets) + " |"
    lines = [header, "|---|" + "---|" * (len(methods) * len(budgets))]
    for q, name in enumerate(names):
        cells = [f"{np.quantile(chosen[m][:, k, :, q], 0.5, method='lower'):.0e}"  # a grid value
                 for m in methods for k in range(len(budgets))]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


VIEW_TITLES = {"fixed": "fixed scales s_d (the paper's protocol)", "unit": "unit scales (every s_d = 1)",
               "label_variance": "label-variance scaling (each term divided by its labels' variance)"}


def view_table(results: dict[str, Any], view: str) -> str:
    """Accuracy AUC per family in one quantity view: both methods (seed means) and their paired delta
    per probe kind, the constant probe and the oracle rows (``results["quantity_views"]``)."""
    from training.eval.oracle_report import ROW_LABELS

    entry = results["quantity_views"]["views"][view]
    groups = list(results["config"]["families"]) + ["equal_weighted"]
    lines = ["| Row | " + " | ".join(FAMILY_LABELS.get(g, g) for g in groups) + " |", "|---|" + "---|" * len(groups)]
    for kind in ("z", "h"):
        label = KIND_LABELS[kind].split(" (")[0]
        for method in ("cs-jepa", "future-recon"):
            cells = [_num(entry["method_mean"][kind][method][g]) for g in groups]
            lines.append(f"| {METHOD_LABELS[method]}, {label} | " + " | ".join(cells) + " |")
        effects = entry["effects"][kind]
        lines.append(f"| Δ {label} [{_ci_label(results)}] | " + " | ".join(effect_cell(effects[g]) for g in groups) + " |")
        lines.append(f"| p of Δ {label} | " + " | ".join(p_text(effects[g]["p_value"]) for g in groups) + " |")
    lines.append("| Constant probe (label mean) | " + " | ".join(_num(entry["constant"][g]) for g in groups) + " |")
    for row, values in entry["oracle"].items():
        lines.append(f"| Oracle: {ROW_LABELS.get(row, row)} | " + " | ".join(_num(values[g]) for g in groups) + " |")
    return "\n".join(lines)


def views_section(results: dict[str, Any]) -> list[str]:
    """The ``Quantity views`` part of ``table.md``: one ``view_table`` per view, the primary first."""
    views = results["quantity_views"]
    order = [views["primary"], *(v for v in views["views"] if v != views["primary"])]
    parts = ["## Quantity views", "",
             "Accuracy error AUC per family in three weightings of the collective quantities, all from the same "
             "fixed-scale scores (no model rerun): the fixed scales (the paper's), unit scales and label-variance "
             "scaling. Methods are seed means; Δ is Future-Recon minus CS-JEPA (positive favours CS-JEPA). "
             "Beside them the constant probe and the oracle rows: what the dataset allows a probe on the true "
             "targets (persistence predicts y(t) for y(t+4)).", ""]
    if views.get("flat_quantities"):
        parts += [f"Quantities whose labels do not vary weigh 0 under label-variance scaling: "
                  f"{', '.join(views['flat_quantities'])}.", ""]
    oracle = results.get("oracle") or {}
    notes = list(oracle.get("notes") or []) + ([oracle["skipped"]] if oracle.get("skipped") and
                                                not oracle.get("notes") else [])
    if notes:
        parts += [f"Oracle: {'; '.join(notes)}.", ""]
    for view in order:
        title = VIEW_TITLES.get(view, view) + (" — primary" if view == views["primary"] else "")
        parts += [f"### {title}", "", view_table(results, view), ""]
    return parts


def _unshared_note(results: dict[str, Any], kind: str) -> str:
    """The caption's note when ``quantity_table`` leaves the shares out (the delta may be zero)."""
    overall = results["effects"][kind]["acc"]["equal_weighted"]["auc"]
    if overall["ci_low"] <= 0.0 <= overall["ci_high"]:
        return "; no shares of the accuracy Δ, whose interval covers zero"
    return ""


def markdown_report(results: dict[str, Any]) -> str:
    """The whole ``table.md``: Table III for the Z_hat probe and the h_t probe, each with its learning
    curve and per-quantity breakdown."""
    n_seeds = len(results["pairs"])
    parts = [
        "# Label-efficiency evaluation",
        "",
        f"Values are Future-Recon minus CS-JEPA error AUC (AUC = "
        f"{' + '.join(f'{w:g} E{b}' for w, b in zip(results['config']['auc_weights'], results['config']['budgets']))})"
        f" with {results['config']['confidence']:.0%} percentile-bootstrap CIs over {n_seeds} paired outer seeds "
        f"({results['config']['n_bootstrap']} resamples); positive favours CS-JEPA. p is the "
        f"{'exact' if n_seeds <= EXACT_MAX_SEEDS else 'Monte-Carlo'} two-sided "
        "sign-flip test on the seed mean.",
        "",
    ]
    deviations = results.get("protocol_deviations") or []
    if deviations:
        parts += [f"**Not the paper's protocol (a sensitivity analysis or a smaller preset):** "
                  f"{'; '.join(deviations)}.", ""]
    excluded = results["config"].get("exclude_quantities") or []
    if excluded:  # results written before protocol_deviations existed still get the label
        label = "The" if deviations else "**Sensitivity analysis, not the paper's protocol:** the"
        parts += [f"{label} endpoints average {len(results['quantity_names'])} quantities; left out: "
                  f"{', '.join(excluded)}.", ""]
    by_variance = results["config"].get("quantity_scaling", "fixed") == "label_variance"
    if by_variance:
        parts += ["Every quantity's E_acc and E_agr term is divided by the variance of its scored labels "
                  "(the mean of the families' variances), not weighed by the fixed scales: each quantity "
                  "counts by its error relative to its spread.", ""]
    spread_note = "the variance of the evaluation labels in units of each quantity's fixed scale, " + (
        "which these endpoints divide by" if by_variance else "i.e. how much that quantity can weigh in E_acc")
    for kind in ("z", "h"):
        parts += [f"## {KIND_LABELS[kind]}", "", effects_table(results, kind), "",
                  "Equal-weighted four-family absolute accuracy error:", "", curve_table(results, kind), "",
                  "Per collective quantity (equal-weighted over the families; the last column, where "
                  f"present, is {spread_note}{_unshared_note(results, kind)}):", "",
                  quantity_table(results, kind), ""]
        if results.get("constant_probe"):
            parts += ["Accuracy AUC against the constant probe (equal-weighted over the families; methods "
                      "averaged over the seeds). The constant predicts, for every robot, the mean label of the "
                      "rows its probe would be fitted on; a ratio below 1 means the probe reads the quantity "
                      "from its features:", "", constant_table(results, kind), ""]
        if results.get("selected_ridge_alpha"):
            grid = ", ".join(f"{a:g}" for a in results["config"]["ridge_alpha_grid"])
            parts += [f"Ridge alpha chosen per quantity by {results['config']['cv_folds']}-fold cross-validation "
                      f"over each probe's labelled episodes, grouped by episode (grid {grid}; lower median over the "
                      "draws and seeds):", "", alpha_table(results, kind), ""]
    if results.get("quantity_views"):  # results written before the views existed render as they were
        parts += views_section(results)
    parts += [f"Dataset manifest sha256: `{results['dataset_manifest_sha256']}`", ""]
    return "\n".join(parts)


REPORT_FILES = ("table.md", "learning_curve.png", "auc_reduction.png", "seed_effects.png")
"""What ``write_reports`` writes into ``OUT`` (next to ``results.json``)."""


def write_reports(results: dict[str, Any], out: Path) -> list[Path]:
    """Write ``table.md`` and the three figures into ``out``; returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    table = out / REPORT_FILES[0]
    table.write_text(markdown_report(results))
    figures = [out / name for name in REPORT_FILES[1:]]
    plot_learning_curve(results, figures[0])
    plot_auc_reduction(results, figures[1])
    plot_seed_effects(results, figures[2])
    return [table, *figures]
