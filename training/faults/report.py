"""The fault matrix's report: Table V's layout with the paper's numbers beside ours, every outcome's
paired effect per scope, collisions per controller, the decision-agreement study and the figures.

``write_faults_report(study, rows, out_dir, meta, trajectories)`` writes ``results.json`` (meta,
study and the episode rows), ``table.md``, ``utility.png`` and ``trajectory-<controller>.png`` per
trajectory run, each atomically.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

from swarm_common.atomic import atomic_write, atomic_write_json, atomic_write_text
from training.eval.labels import paper_number as _num
from training.faults.figures import label, plot_utility, replay_trajectory
from training.faults.study import AGREEMENT, LOWER_IS_BETTER

OUTCOME_LABELS = {"utility": "Composite utility", "task_score": "Task score", "connectivity": "Connectivity",
                  "collision_fraction": "Collision fraction", "collision_frames": "Collision frames",
                  "near_collision_frames": "Near-collision frames", "all_agree": "All-receiver first-action agreement",
                  "pairwise_disagreement": "Pairwise plan disagreement"}
TABLE_V_OUTCOMES = ("utility", "task_score", "connectivity")
PAPER_P_ALL = 0.000031  # 2 / 2^16, as the paper prints it
PAPER_TABLE_V: dict[tuple[str, str], tuple[float, float, float, int, float]] = {
    ("utility", "future-recon"): (0.02088, 0.00490, 0.03606, 12, 0.02295),
    ("task_score", "future-recon"): (0.01344, 0.00311, 0.02324, 11, 0.02371),
    ("connectivity", "future-recon"): (0.01487, 0.00348, 0.02550, 11, 0.02197),
    ("utility", "nominal"): (0.03324, 0.02172, 0.04481, 16, PAPER_P_ALL),
    ("task_score", "nominal"): (0.02124, 0.01381, 0.02882, 16, PAPER_P_ALL),
    ("connectivity", "nominal"): (0.02401, 0.01596, 0.03204, 16, PAPER_P_ALL),
}
"""Table V (pooled over clean and fault episodes, n = 16 seeds): (delta, CI low, CI high, favourable, p)."""
PAPER_AGREEMENT = {"all_agree": (0.14472, 0.10282, 0.18618, 15), "pairwise_disagreement": (-0.05888, -0.07701, -0.04048, 15)}
"""The paper's decision-agreement study against Future-Recon (single-axis; n = 16 seeds)."""
PAPER_SEEDS = 16
REPORT_FILES = ("results.json", "table.md", "utility.png")


def _p(x: float) -> str:
    """A sign-flip p as the paper prints it: 0.02295, 0.000031."""
    return f"{x:.6f}" if x < 1e-3 else f"{x:.6g}"


def _effect_cell(e: Mapping[str, Any]) -> str:
    return f"{_num(e['mean'], True)} [{_num(e['ci_low'], True)}, {_num(e['ci_high'], True)}]"


def _scope_label(scope: str) -> str:
    if scope == "pooled":
        return "Pooled"
    if scope.startswith("condition:"):
        return scope.split(":", 1)[1]
    return f"N = {scope[1:]}"


def _table_v(study: Mapping[str, Any]) -> list[str]:
    n = len(study["seeds"])
    pooled = study["scopes"]["pooled"]
    lines = [f"Table V layout, pooled over every condition and swarm size: ours ({n} seeds) | paper "
             f"({PAPER_SEEDS} seeds). Δ is CS-JEPA minus comparator; higher is better; "
             f"{100 * study['confidence']:g}% percentile bootstrap CI over seeds ({study['n_resamples']:,} "
             "resamples); p: exact sign-flip.", "",
             "| Outcome | Comparator | Δ [95% CI] | Fav. | p | Paper Δ [95% CI] | Paper fav. | Paper p |",
             "|---|---|---|---|---|---|---|---|"]
    for comparator in study["comparators"]:
        for outcome in TABLE_V_OUTCOMES:
            e = pooled[outcome]["effects"][comparator]
            paper = PAPER_TABLE_V.get((outcome, comparator))
            paper_cells = ([f"{_num(paper[0], True)} [{_num(paper[1])}, {_num(paper[2])}]",
                            f"{paper[3]}/{PAPER_SEEDS}", _p(paper[4])] if paper else ["–", "–", "–"])
            lines.append(f"| {OUTCOME_LABELS[outcome]} | {label(comparator)} | {_effect_cell(e)} | "
                         f"{e['n_favourable']}/{e['n_seeds']} | {_p(e['p_value'])} | " + " | ".join(paper_cells) + " |")
    return lines


def _effects_by_scope(study: Mapping[str, Any]) -> list[str]:
    lines = ["", "Every outcome's paired effect per scope (Δ = CS-JEPA - comparator; favourable: Δ > 0, or "
             f"Δ < 0 for {', '.join(OUTCOME_LABELS[o].lower() for o in sorted(LOWER_IS_BETTER) if o in OUTCOME_LABELS and o not in AGREEMENT)}).",
             "", "| Scope | Outcome | Comparator | CS-JEPA mean | Comparator mean | Δ [95% CI] | Fav. | p |",
             "|---|---|---|---|---|---|---|---|"]
    for scope, block in study["scopes"].items():
        for outcome, entry in block.items():
            for comparator, e in entry["effects"].items():
                lines.append(f"| {_scope_label(scope)} | {OUTCOME_LABELS[outcome]} | {label(comparator)} | "
                             f"{_num(entry['mean'][study['candidate']])} | {_num(entry['mean'][comparator])} | "
                             f"{_effect_cell(e)} | {e['n_favourable']}/{e['n_seeds']} | {_p(e['p_value'])} |")
    return lines


def _collisions(study: Mapping[str, Any], rows: Sequence[Mapping[str, Any]]) -> list[str]:
    controllers = [study["candidate"], *study["comparators"]]
    lines = ["", "Collisions and near collisions per controller, summed over every episode of every seed "
             "(near collision: two active robots closer than 2 R_COLLIDE).", "",
             "| Controller | Episodes | Episodes with a collision | Collision frames | Near-collision frames |",
             "|---|---|---|---|---|"]
    for c in controllers:
        mine = [r for r in rows if r["controller"] == c]
        lines.append(f"| {label(c)} | {len(mine)} | {sum(1 for r in mine if r['collision_frames'] > 0)} | "
                     f"{sum(r['collision_frames'] for r in mine)} | {sum(r['near_collision_frames'] for r in mine)} |")
    return lines


def _agreement(study: Mapping[str, Any]) -> list[str]:
    lines = ["", "Decision agreement of the receiver-local planners (Δ = CS-JEPA - comparator; favourable: "
             "higher agreement, lower disagreement). Paper: the single-axis study, 16 seeds.", "",
             "| Scope | Outcome | Comparator | CS-JEPA mean | Comparator mean | Δ [95% CI] | Fav. | p | Paper |",
             "|---|---|---|---|---|---|---|---|---|"]
    for scope, block in study["agreement"].items():
        for outcome, entry in block.items():
            for comparator, e in entry["effects"].items():
                paper = PAPER_AGREEMENT.get(outcome) if scope == "pooled" and comparator == "future-recon" else None
                paper_cell = (f"{_num(paper[0], True)} [{_num(paper[1], True)}, {_num(paper[2], True)}] "
                              f"{paper[3]}/{PAPER_SEEDS}" if paper else "–")
                lines.append(f"| {_scope_label(scope)} | {OUTCOME_LABELS[outcome]} | {label(comparator)} | "
                             f"{_num(entry['mean'][study['candidate']])} | {_num(entry['mean'][comparator])} | "
                             f"{_effect_cell(e)} | {e['n_favourable']}/{e['n_seeds']} | {_p(e['p_value'])} | "
                             f"{paper_cell} |")
    return lines


def table_markdown(study: Mapping[str, Any], rows: Sequence[Mapping[str, Any]]) -> str:
    """Table V (ours beside the paper's), the per-scope effects, collisions and decision agreement."""
    return "\n".join([*_table_v(study), *_effects_by_scope(study), *_collisions(study, rows),
                      *_agreement(study)]) + "\n"


def _heading(study: Mapping[str, Any], meta: Mapping[str, Any]) -> str:
    cfg = meta.get("faults_config", {})
    return (f"Closed-loop fault matrix, {len(study['seeds'])} outer seeds, {cfg.get('episodes', '?')} episodes "
            f"of {cfg.get('steps', '?')} steps per cell (world {meta.get('world', '?')})")


def write_faults_report(study: Mapping[str, Any], rows: Sequence[Mapping[str, Any]], out_dir: str | Path,
                        meta: Mapping[str, Any], trajectories: Mapping[str, Path] | None = None) -> dict[str, Path]:
    """Write the report files into ``out_dir``; returns file name -> path. A trajectory picture that
    the replay cannot draw is named in results.json's ``meta.trajectory_errors``, not fatal."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {name: out / name for name in REPORT_FILES}
    errors = {}
    for controller, run in (trajectories or {}).items():
        path = out / f"trajectory-{controller}.png"
        problem = replay_trajectory(run, path)
        if problem is None:
            paths[path.name] = path
        else:
            errors[controller] = problem
    controllers = [study["candidate"], *study["comparators"]]
    cfg = meta.get("faults_config", {})
    atomic_write(paths["utility.png"], lambda handle: plot_utility(
        rows, study["seeds"], controllers, cfg.get("n_resamples", study["n_resamples"]), study["stats_seed"],
        handle, _heading(study, meta)))
    atomic_write_text(paths["table.md"], table_markdown(study, rows))
    atomic_write_json(paths["results.json"], {"meta": {**meta, "trajectory_errors": errors}, **study,
                                              "rows": list(rows)}, indent=1)
    return paths


__all__ = ["PAPER_AGREEMENT", "PAPER_TABLE_V", "REPORT_FILES", "table_markdown", "write_faults_report"]
