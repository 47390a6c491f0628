"""Paired cohort summaries: per-run AUCs, paired effects, learning curves, relative reductions.

``summarise_runs`` turns the per-run scores (``training.eval.pipeline.score_run``) of paired seeds
into the results dict of ``swarm-eval`` (docs/evaluation.md has every formula).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from training.eval.pipeline import FEATURE_KINDS, EvalConfig, EvalConfigError, RunScores


REFERENCE_METHOD = "future-recon"  # delta = AUC_reference - AUC_candidate: positive favours CS-JEPA
CANDIDATE_METHOD = "cs-jepa"
METRICS = ("acc", "agr")


@dataclass
class ScoredRun:
    """One evaluated stage-1 run."""

    run_id: str
    method: str
    seed: int
    scores: RunScores


def run_summary(scores: RunScores, cfg: EvalConfig, kept: Sequence[int] | None = None,
                quantity_weights: dict[str, np.ndarray] | None = None,
                ) -> dict[str, dict[str, dict[str, dict[str, Any]]]]:
    """``kind -> metric -> family|'equal_weighted' -> {by_budget_draw, by_budget, auc, per_quantity_*}``.

    Episode values are task-balanced per family; ``by_budget`` averages the draws (and the ``kept``
    quantity indices, default all); ``auc`` applies the budget weights; ``equal_weighted`` is the
    mean of the families' values; ``per_quantity_*`` lists the kept quantities only.
    ``quantity_weights`` (``metric -> [Q_kept]``) multiplies each kept quantity's values first.
    """
    from training.eval.endpoints import budget_auc, task_balanced_mean

    out: dict[str, dict[str, dict[str, dict[str, Any]]]] = {}
    for f_idx, kind in enumerate(FEATURE_KINDS):
        out[kind] = {}
        for metric in METRICS:
            arrays = getattr(scores, metric)
            per_family = {
                fam: task_balanced_mean(arrays[fam][:, f_idx], scores.tasks[fam]) for fam in cfg.families
            }  # fam -> [K, Dr, Q]
            if kept is not None:
                per_family = {fam: tb[..., list(kept)] for fam, tb in per_family.items()}  # [K, Dr, Q_kept]
            if quantity_weights is not None:
                per_family = {fam: tb * quantity_weights[metric] for fam, tb in per_family.items()}  # [K, Dr, Q]
            per_family["equal_weighted"] = np.mean([per_family[fam] for fam in cfg.families], axis=0)
            entry = {}
            for fam, tb in per_family.items():
                per_quantity = tb.mean(axis=1)  # [K, Q] draw-averaged
                by_budget = tb.mean(axis=2).mean(axis=1)  # [K]
                entry[fam] = {
                    "by_budget_draw": tb.mean(axis=2).tolist(),  # [K, Dr]
                    "by_budget": by_budget.tolist(),
                    "auc": float(budget_auc(by_budget, cfg.auc_weights)),
                    "per_quantity_by_budget": per_quantity.tolist(),
                    "per_quantity_auc": budget_auc(per_quantity, cfg.auc_weights).tolist(),  # [Q]
                }
            out[kind][metric] = entry
    return out


def pair_runs(runs: Sequence[ScoredRun]) -> list[tuple[int, ScoredRun, ScoredRun]]:
    """``(seed, reference run, candidate run)`` per seed; raises ``EvalConfigError`` if unpaired."""
    by_key: dict[tuple[str, int], ScoredRun] = {}
    for run in runs:
        if run.method not in (REFERENCE_METHOD, CANDIDATE_METHOD):
            raise EvalConfigError(f"run {run.run_id}: unknown method {run.method!r}")
        if (run.method, run.seed) in by_key:
            raise EvalConfigError(f"two {run.method} runs with seed {run.seed}: "
                                  f"{by_key[(run.method, run.seed)].run_id} and {run.run_id}")
        by_key[(run.method, run.seed)] = run
    seeds = sorted({seed for _, seed in by_key})
    for seed in seeds:
        for method in (REFERENCE_METHOD, CANDIDATE_METHOD):
            if (method, seed) not in by_key:
                other = by_key[(CANDIDATE_METHOD if method == REFERENCE_METHOD else REFERENCE_METHOD, seed)]
                raise EvalConfigError(f"run {other.run_id} (seed {seed}) has no {method} partner")
    return [(s, by_key[(REFERENCE_METHOD, s)], by_key[(CANDIDATE_METHOD, s)]) for s in seeds]


def summarise_runs(runs: Sequence[ScoredRun], cfg: EvalConfig, quantity_names: Sequence[str] | None = None,
                   quantity_weights: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Per-run summaries, paired effects, learning curves and relative AUC reductions.

    ``quantity_names`` (the scores' Q axis) is needed only when ``cfg.exclude_quantities`` is set;
    the result's ``quantity_names`` are the quantities it averaged over. ``quantity_weights``
    (``metric -> [Q_kept]``, ``training.eval.quantity_views.label_variance_weights``) is needed, and
    only allowed, when ``cfg.quantity_scaling`` is ``label_variance``."""
    from training.eval.statistics import mean_ci, paired_effect

    pairs = pair_runs(runs)
    kept = None
    if cfg.exclude_quantities:
        if quantity_names is None:
            raise EvalConfigError("exclude_quantities needs the quantity names")
        kept = cfg.kept_quantities(quantity_names)
    if (quantity_weights is None) != (cfg.quantity_scaling == "fixed"):
        raise EvalConfigError(f"quantity_scaling {cfg.quantity_scaling}: quantity weights are "
                              f"{'missing' if quantity_weights is None else 'given but unused'}")
    summaries = {run.run_id: run_summary(run.scores, cfg, kept, quantity_weights) for run in runs}
    stat_kw = dict(n_resamples=cfg.n_bootstrap, confidence=cfg.confidence, seed=cfg.stats_seed)
    groups = list(cfg.families) + ["equal_weighted"]
    effects: dict[str, Any] = {}
    curves: dict[str, Any] = {}
    reductions: dict[str, Any] = {}
    for kind in FEATURE_KINDS:
        effects[kind], curves[kind], reductions[kind] = {}, {}, {}
        for metric in METRICS:
            effects[kind][metric], reductions[kind][metric] = {}, {}
            curves[kind][metric] = {REFERENCE_METHOD: {}, CANDIDATE_METHOD: {}}
            for group in groups:
                def seed_values(field: str, column: int) -> list[np.ndarray]:
                    # column 1 = reference run, 2 = candidate run of each (seed, ref, cand) pair
                    return [np.asarray(summaries[p[column].run_id][kind][metric][group][field]) for p in pairs]

                ref_auc, cand_auc = np.array(seed_values("auc", 1)), np.array(seed_values("auc", 2))  # [S]
                ref_q = np.stack(seed_values("per_quantity_auc", 1))  # [S, Q]
                cand_q = np.stack(seed_values("per_quantity_auc", 2))
                effects[kind][metric][group] = {
                    "auc": paired_effect(ref_auc, cand_auc, **stat_kw).to_dict(),
                    "per_quantity_auc": [paired_effect(ref_q[:, q], cand_q[:, q], **stat_kw).to_dict()
                                         for q in range(ref_q.shape[1])],
                }
                ref_mean = float(ref_auc.mean())
                reductions[kind][metric][group] = (
                    100.0 * (ref_mean - float(cand_auc.mean())) / ref_mean if ref_mean > 0 else float("nan"))
                for column, method in ((1, REFERENCE_METHOD), (2, CANDIDATE_METHOD)):
                    by_budget = np.stack(seed_values("by_budget", column))  # [S, K]
                    curves[kind][metric][method][group] = [
                        dict(zip(("mean", "ci_low", "ci_high"), mean_ci(by_budget[:, k], **stat_kw)),
                             budget=int(budget))
                        for k, budget in enumerate(cfg.budgets)
                    ]
    names = None if quantity_names is None else [quantity_names[i] for i in (kept or range(len(quantity_names)))]
    return {
        **({"quantity_names": names} if names is not None else {}),
        "pairs": [{"seed": s, REFERENCE_METHOD: ref.run_id, CANDIDATE_METHOD: cand.run_id}
                  for s, ref, cand in pairs],
        "per_run": summaries,
        "effects": effects,
        "learning_curves": curves,
        "relative_auc_reduction_pct": reductions,
    }


def summarise_views(runs: Sequence[ScoredRun], cfg: EvalConfig, views: dict[str, dict[str, np.ndarray]],
                    quantity_names: Sequence[str] | None = None) -> dict[str, Any]:
    """``view -> {acc_weights, per_run, method_mean, effects}``: the accuracy AUCs of every run (per
    kind and family|'equal_weighted'), their seed means per method and the paired effects, with each
    kept quantity's fixed-scale terms weighed by ``views[view]`` (``metric -> [Q_kept]``,
    ``training.eval.quantity_views.view_weights``): cached scores reweighted, no model rerun."""
    from training.eval.statistics import paired_effect

    pairs = pair_runs(runs)
    kept = cfg.kept_quantities(quantity_names) if cfg.exclude_quantities else None
    stat_kw = dict(n_resamples=cfg.n_bootstrap, confidence=cfg.confidence, seed=cfg.stats_seed)
    groups = list(cfg.families) + ["equal_weighted"]
    out: dict[str, Any] = {}
    for view, weights in views.items():
        per_run = {}
        for run in runs:
            summary = run_summary(run.scores, cfg, kept, weights)
            per_run[run.run_id] = {kind: {g: summary[kind]["acc"][g]["auc"] for g in groups} for kind in FEATURE_KINDS}
        effects: dict[str, Any] = {}
        means: dict[str, Any] = {}
        for kind in FEATURE_KINDS:
            columns = {method: {g: np.array([per_run[p[column].run_id][kind][g] for p in pairs]) for g in groups}
                       for column, method in ((1, REFERENCE_METHOD), (2, CANDIDATE_METHOD))}  # [S] each
            means[kind] = {method: {g: float(v.mean()) for g, v in by_group.items()}
                           for method, by_group in columns.items()}
            effects[kind] = {g: paired_effect(columns[REFERENCE_METHOD][g], columns[CANDIDATE_METHOD][g],
                                              **stat_kw).to_dict() for g in groups}
        out[view] = {"acc_weights": np.asarray(weights["acc"]).tolist(), "per_run": per_run,
                     "method_mean": means, "effects": effects}
    return out
