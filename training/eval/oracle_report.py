"""The oracle's files: ``oracle.json`` (everything), ``oracle.md`` (tables), ``oracle.png`` (figure)
and ``oracle_config.json`` (the resolved config), each written atomically."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from swarm_common.atomic import atomic_write, atomic_write_json, atomic_write_text
from training.eval.figures import save_figure
from training.eval.labels import FAMILY_LABELS

ROW_LABELS = {
    "constant": "constant probe",
    "persistence_t2": "persistence y(t) vs y(t+2)",
    "persistence_t4": "persistence y(t) vs y(t+4)",
    "paper_R": "paper probe on true R(t+4)",
    "paper_Z": "paper probe on true Z(t+4)",
    "paper_y_t": "paper probe on true y(t)",
    "cv_R": "CV-alpha probe on true R(t+4)",
    "cv_Z": "CV-alpha probe on true Z(t+4)",
}
CRITERIA = ("C1_R", "C1_Z", "C1b_R", "C1b_Z", "C2", "C3")
OUTPUT_FILES = ("oracle.json", "oracle.md", "oracle.png", "oracle_config.json")


def json_ready(value: Any) -> Any:
    """``value`` with every non-finite float as None (JSON has no NaN or infinity)."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_oracle(report: dict[str, Any], out: Path) -> list[Path]:
    """Write the four files of ``report`` into ``out`` (made if missing); returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "oracle.json", json_ready(report), indent=1)
    atomic_write_json(out / "oracle_config.json", report["config"], indent=1)
    atomic_write_text(out / "oracle.md", oracle_markdown(report))
    fig = oracle_figure(report)
    atomic_write(out / "oracle.png", lambda handle: save_figure(fig, handle))
    return [out / name for name in OUTPUT_FILES]


def _number(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.4g}"


def _verdict(entry: dict[str, Any] | None) -> str:
    if entry is None:
        return "not computed"
    if entry.get("criterion") is False:
        return ("no worse" if entry["pass"] else "worse") + " (no criterion)"
    return "PASS" if entry["pass"] else "FAIL"


def _criterion_text(name: str, entry: dict[str, Any] | None) -> str:
    if entry is None:
        return "not computed"
    if name.startswith("C1_"):
        figures = f"ratio {_number(entry['auc_ratio'])}, beats on {entry['quantities_beaten']}"
    elif name.startswith("C1b"):
        figures = ", ".join(f"{b}: {_number(v['probe'])} vs {_number(v['constant'])}"
                            for b, v in entry["by_budget"].items())
    elif name == "C2":
        figures = f"{entry['quantities_within']} quantities"
    else:
        figures = f"t+4 {_number(entry['ratio_t4'])}" + (
            f", t+2 {_number(entry['ratio_t2'])}" if "ratio_t2" in entry else "")
    return f"{_verdict(entry)} ({figures})"


def oracle_markdown(report: dict[str, Any]) -> str:
    """The readable tables of ``report``: AUCs, criteria, per-quantity statistics."""
    groups, cfg = report["groups"], report["config"]
    head = "| | " + " | ".join(FAMILY_LABELS.get(g, g) for g in groups) + " |"
    rule = "|---" * (len(groups) + 1) + "|"
    lines = ["# Oracle: what the dataset allows a probe", "",
             f"Dataset manifest sha256 `{report['dataset']['manifest_sha256']}`; stage 0: "
             + (f"`{report['stage0']['path']}` (sha256 `{report['stage0']['sha256'][:16]}`)" if report["stage0"]
                else "none (no Z rows)") + f"; budgets {', '.join(map(str, report['budgets']))}.", ""]
    for view in report["views"]["names"]:
        title = {"fixed": "fixed scales (primary; the criteria read these)", "unit": "unit scales",
                 "label_variance": "label-variance scaling"}[view]
        lines += [f"## Accuracy AUC, {title}", "", head, rule]
        for row in report["rows"]:
            cells = [_number(report["scores"][row][g][view]["auc"]) for g in groups]
            lines.append(f"| {ROW_LABELS[row]} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Criteria (fixed scales)", "",
              f"C1: CV probe >= {cfg['c1_ratio']:g}x better than the constant and better on >= "
              f"{cfg['c1_min_quantities']} quantities; C1b: paper probe no worse than the constant at "
              f"{', '.join(map(str, cfg['c1b_budgets']))} labels; C2: within-episode share >= "
              f"{cfg['c2_within_share']:g} for >= {cfg['c2_min_quantities']} quantities; C3: persistence "
              f"error / constant >= {cfg['c3_persistence_share']:g}.", "", head, rule]
    for name in CRITERIA:
        cells = [_criterion_text(name, report["criteria"][g][name]) for g in groups]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    names = report["quantity_names"]
    ratio_rows = [r for r in report["rows"] if r != "constant"]
    for family in report["families"]:
        stats = report["label_statistics"][family]
        const = report["scores"]["constant"][family]["fixed"]["per_quantity_auc"]
        lines += ["", f"## Per quantity: {FAMILY_LABELS.get(family, family)}", "",
                  "AUC ratios are constant / row (above 1: the row beats the constant).", "",
                  "| quantity | within-episode share | change fraction | "
                  + " | ".join(f"{r} ratio" for r in ratio_rows) + " |", "|---" * (3 + len(ratio_rows)) + "|"]
        for q, name in enumerate(names):
            ratios = [const[q] / v if (v := report["scores"][r][family]["fixed"]["per_quantity_auc"][q]) > 0
                      else None for r in ratio_rows]
            lines.append(f"| {name} | {stats['within_episode_share'][q]:.3f} | {stats['change_fraction'][q]:.3f} | "
                         + " | ".join(_number(x) for x in ratios) + " |")
        ranks = stats["effective_rank"]
        if ranks:
            lines += ["", "Effective rank of the standardised true targets: " + "; ".join(
                f"{t}: {r['effective_rank']:.1f} of {r['n_features']} ({r['n_small_eigenvalues']} eigenvalues "
                f"below {cfg['eigen_floor']:g} of the largest, {r['n_constant_features']} constant)"
                for t, r in ranks.items())]
    seconds = ", ".join(f"{k} {v:.1f} s" for k, v in report["seconds"].items())
    lines += ["", f"Compute time: {seconds}.", ""]
    return "\n".join(lines)


def oracle_figure(report: dict[str, Any]) -> Figure:
    """Per family: the rows' fixed-scale AUC (log axis, the constant as a line) and the
    within-episode shares per quantity (the C2 threshold as a line)."""
    families, rows = report["families"], [r for r in report["rows"] if r != "constant"]
    fig = Figure(figsize=(3.2 * len(families), 6.4))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, len(families), squeeze=False)
    for j, family in enumerate(families):
        top, bottom = axes[0, j], axes[1, j]
        values = [report["scores"][r][family]["fixed"]["auc"] for r in rows]
        top.barh(range(len(rows)), np.maximum(values, 1e-12), color="tab:blue")
        top.axvline(report["scores"]["constant"][family]["fixed"]["auc"], color="k", ls="--", label="constant")
        top.set_xscale("log")
        top.set_yticks(range(len(rows)), [r if j == 0 else "" for r in rows], fontsize=7)
        top.set_title(FAMILY_LABELS.get(family, family), fontsize=9)
        top.tick_params(axis="x", labelsize=7)
        share = report["label_statistics"][family]["within_episode_share"]
        bottom.bar(range(len(share)), share, color="tab:orange")
        bottom.axhline(report["config"]["c2_within_share"], color="k", ls="--")
        bottom.set_ylim(0, 1)
        bottom.set_xticks(range(len(share)), report["quantity_names"], rotation=90, fontsize=6)
        bottom.tick_params(axis="y", labelsize=7)
    axes[0, 0].legend(fontsize=7, loc="lower right")
    axes[0, 0].set_xlabel("accuracy AUC (fixed scales)", fontsize=7)
    axes[1, 0].set_ylabel("within-episode share", fontsize=7)
    fig.tight_layout()
    return fig
