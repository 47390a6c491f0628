"""The value study's report: Table IV's layout with our numbers beside the paper's, every
endpoint's paired effect, and the figure (``training.value.figures``).

``write_value_report(study, out_dir, meta)`` writes ``results.json`` (the study and ``meta``:
commands, commit, date, host, as given), ``table.md`` and ``value.png``, each atomically.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from swarm_common.atomic import atomic_write, atomic_write_json, atomic_write_text
from training.eval.labels import METHOD_LABELS, paper_number as _num
from training.value.figures import SCOPE_LABELS, plot_value
from training.value.study import METRICS

PAPER_P = 0.0078125  # 2 / 2^8: all 8 seeds favour CS-JEPA
PAPER_TABLE_IV: dict[str, dict[str, float | int]] = {
    scope: {"cs_mse": cs, "fr_mse": fr, "reduction": red, "pearson_delta": dr,
            "n_favourable": 8, "n_seeds": 8, "p_value": PAPER_P}
    for scope, (cs, fr, red, dr) in {
        "overall": (0.01553, 0.02847, 0.4546, 0.12907),
        "n8": (0.02011, 0.04286, 0.5307, 0.13967),
        "n16": (0.01418, 0.01768, 0.1977, 0.12105),
        "n32": (0.01228, 0.02487, 0.5062, 0.13044),
    }.items()
}
"""The paper's Table IV per scope; every MSE and Pearson effect favours CS-JEPA in 8/8 seeds."""
METRIC_LABELS = {"mse": "Value MSE", "pearson": "Within-context Pearson", "regret": "Selected-plan regret"}
REPORT_FILES = ("results.json", "table.md", "value.png")


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.2f}%"


def _p(x: float) -> str:
    """An exact sign-flip p (a multiple of 2^-n) in full: 0.0078125."""
    return f"{x:.8g}"


def _cell(ours: str, paper: str | None) -> str:
    return f"{ours} ({paper})" if paper is not None else ours


def _label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


def table_markdown(study: dict[str, Any]) -> str:
    """Table IV (ours, with the paper's value in parentheses) and a table of every endpoint's
    paired delta [CI], favourable seeds and exact sign-flip p."""
    candidate, reference = study["methods"]
    n = len(study["seeds"])
    ci = f"{100 * study['confidence']:g}% CI"
    lines = [
        f"Value estimation over {n} paired seeds: ours (paper). Lower MSE is better; a positive "
        f"Pearson Δ ({study['orientation']['pearson']}) favours {_label(candidate)}.",
        "",
        f"| Scope | {_label(candidate)} MSE | {_label(reference)} MSE | Reduction | "
        "Within-context Pearson Δ |",
        "|---|---|---|---|---|",
    ]
    for scope, block in study["scopes"].items():
        paper = PAPER_TABLE_IV.get(scope)
        mse, pearson = block["mse"], block["pearson"]
        lines.append("| " + " | ".join([
            SCOPE_LABELS.get(scope, scope),
            _cell(_num(mse["mean"][candidate]), paper and _num(paper["cs_mse"])),
            _cell(_num(mse["mean"][reference]), paper and _num(paper["fr_mse"])),
            _cell(_pct(mse["reduction"]), paper and _pct(paper["reduction"])),
            _cell(_num(pearson["effect"]["mean"], signed=True), paper and _num(paper["pearson_delta"], signed=True)),
        ]) + " |")
    lines += [
        "",
        f"Paired effects per seed (positive favours {_label(candidate)}; mse and regret: "
        f"{study['orientation']['mse']}; pearson: {study['orientation']['pearson']}). "
        f"{ci}: percentile bootstrap over seeds ({study['n_resamples']:,} resamples); p: exact sign-flip. "
        "The paper reports no regret numbers.",
        "",
        f"| Scope | Endpoint | Δ [{ci}] | Fav. | p | Paper (fav., p) |",
        "|---|---|---|---|---|---|",
    ]
    for scope, block in study["scopes"].items():
        paper = PAPER_TABLE_IV.get(scope)
        for metric in METRICS:
            e = block[metric]["effect"]
            paper_cell = (f"{paper['n_favourable']}/{paper['n_seeds']}, p = {_p(paper['p_value'])}"
                          if paper is not None and metric != "regret" else "–")
            lines.append(
                f"| {SCOPE_LABELS.get(scope, scope)} | {METRIC_LABELS[metric]} | {_num(e['mean'], signed=True)} "
                f"[{_num(e['ci_low'], signed=True)}, {_num(e['ci_high'], signed=True)}] | "
                f"{e['n_favourable']}/{e['n_seeds']} | {_p(e['p_value'])} | {paper_cell} |")
    return "\n".join(lines) + "\n"


def _heading(study: dict[str, Any], meta: dict[str, Any]) -> str:
    """The figure's title; departures from the paper's protocol listed in ``meta`` are named."""
    heading = f"Action-conditioned value estimation, {len(study['seeds'])} paired seeds"
    deviations = meta.get("protocol_deviations") or []
    return heading + ("\nNot the paper's protocol: " + "; ".join(deviations) if deviations else "")


def write_value_report(study: dict[str, Any], out_dir: str | Path, meta: dict[str, Any]) -> dict[str, Path]:
    """Write ``results.json`` ({"meta": meta, **study}), ``table.md`` and ``value.png`` into
    ``out_dir``; returns file name -> path."""
    out = Path(out_dir)
    paths = {name: out / name for name in REPORT_FILES}
    atomic_write_json(paths["results.json"], {"meta": dict(meta), **study}, indent=2)
    atomic_write_text(paths["table.md"], table_markdown(study))
    atomic_write(paths["value.png"], lambda handle: plot_value(study, handle, _heading(study, meta)))
    return paths


__all__ = ["METRIC_LABELS", "PAPER_TABLE_IV", "REPORT_FILES", "table_markdown", "write_value_report"]
