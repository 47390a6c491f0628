"""Paired outer-seed statistics of the closed-loop fault matrix (the paper's Table V).

Input: one row per (controller, outer seed, swarm size, condition, episode) with the episode's
outcomes; a fixed-law controller (nominal) has seed None and is paired with every outer seed (its
episodes are the same ones). Per scope (pooled; per condition; per swarm size) each seed's outcome is
its mean over the scope's episodes, and CS-JEPA minus each comparator is summarised by
``training.eval.statistics.paired_effect`` (seed mean, percentile bootstrap CI, exact sign-flip p).
The delta keeps the paper's sign (CS-JEPA - comparator); "favourable" counts the seeds whose delta
favours CS-JEPA: positive for scores, negative for collisions and plan disagreement.
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from training.eval.statistics import paired_effect

CANDIDATE = "cs-jepa"
OUTCOMES = ("utility", "task_score", "connectivity", "collision_fraction", "collision_frames",
            "near_collision_frames")
AGREEMENT = ("all_agree", "pairwise_disagreement")
"""Decision agreement of the planning controllers (swarm_runtime.decision_stats); none for nominal."""
LOWER_IS_BETTER = frozenset({"collision_fraction", "collision_frames", "near_collision_frames",
                             "pairwise_disagreement"})
CONFIDENCE = 0.95
ROW_KEYS = ("controller", "seed", "robots", "condition", "episode")


def scopes_of(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Scope name -> the row fields it selects: pooled, ``condition:<c>`` and ``n<N>``, in matrix order."""
    conditions = list(dict.fromkeys(r["condition"] for r in rows))
    sizes = sorted({int(r["robots"]) for r in rows})
    return {"pooled": {}, **{f"condition:{c}": {"condition": c} for c in conditions},
            **{f"n{n}": {"robots": n} for n in sizes}}


def _selected(rows: Iterable[Mapping[str, Any]], select: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    return [r for r in rows if all(r[k] == v for k, v in select.items())]


def seed_means(rows: Sequence[Mapping[str, Any]], controller: str, seeds: Sequence[int], outcome: str,
               select: Mapping[str, Any]) -> np.ndarray:
    """Per outer seed [n], the mean of ``outcome`` over the controller's episodes in the scope
    (episodes where the outcome is undefined, None, are left out). A fixed-law controller's rows
    (seed None) give the same mean for every seed."""
    chosen = _selected(rows, {"controller": controller, **select})
    out = []
    for seed in seeds:
        mine = [r for r in chosen if r["seed"] is None or r["seed"] == seed]
        values = [float(r[outcome]) for r in mine if r.get(outcome) is not None]
        if not values:
            raise ValueError(f"faults study: {controller} seed {seed} has no {outcome} in {dict(select) or 'any scope'}")
        out.append(float(np.mean(values)))
    return np.asarray(out)


def _effect(cs: np.ndarray, other: np.ndarray, outcome: str, n_resamples: int, seed: int) -> dict:
    effect = paired_effect(cs, other, n_resamples=n_resamples, confidence=CONFIDENCE, seed=seed).to_dict()
    deltas = np.asarray(effect["deltas"])
    effect["n_favourable"] = int((deltas < 0).sum() if outcome in LOWER_IS_BETTER else (deltas > 0).sum())
    return effect


def check_rows(rows: Sequence[Mapping[str, Any]]) -> None:
    """Every (controller, seed, size, condition, episode) once; ValueError otherwise."""
    keys = [tuple(r[k] for k in ROW_KEYS) for r in rows]
    if len(set(keys)) != len(keys):
        raise ValueError("faults study: an episode row appears twice")


def faults_study(rows: Sequence[Mapping[str, Any]], seeds: Sequence[int], comparators: Sequence[str],
                 n_resamples: int = 100_000, seed: int = 0) -> dict:
    """The matrix's statistics, JSON-ready: per scope, per outcome, each controller's per-seed means
    and the paired effect of CS-JEPA against each comparator; the decision-agreement study of CS-JEPA
    against the other planning controllers."""
    check_rows(rows)
    if len(seeds) < 2:
        raise ValueError(f"faults study needs at least 2 outer seeds, got {len(seeds)}")
    controllers = [CANDIDATE, *comparators]
    planners = [c for c in controllers if any(r["controller"] == c and r["seed"] is not None for r in rows)]
    out: dict[str, Any] = {"candidate": CANDIDATE, "comparators": list(comparators), "seeds": [int(s) for s in seeds],
                           "n_resamples": int(n_resamples), "stats_seed": int(seed), "confidence": CONFIDENCE,
                           "delta": f"{CANDIDATE} - comparator", "lower_is_better": sorted(LOWER_IS_BETTER),
                           "scopes": {}, "agreement": {}}
    for scope, select in scopes_of(rows).items():
        block: dict[str, Any] = {}
        for outcome in OUTCOMES:
            per_seed = {c: seed_means(rows, c, seeds, outcome, select) for c in controllers}
            block[outcome] = {
                "per_seed": {c: v.tolist() for c, v in per_seed.items()},
                "mean": {c: float(v.mean()) for c, v in per_seed.items()},
                "effects": {c: _effect(per_seed[CANDIDATE], per_seed[c], outcome, n_resamples, seed)
                            for c in comparators},
            }
        out["scopes"][scope] = block
        agreement: dict[str, Any] = {}
        for outcome in AGREEMENT if len(planners) >= 2 else ():
            per_seed = {c: seed_means(rows, c, seeds, outcome, select) for c in planners}
            agreement[outcome] = {
                "per_seed": {c: v.tolist() for c, v in per_seed.items()},
                "mean": {c: float(v.mean()) for c, v in per_seed.items()},
                "effects": {c: _effect(per_seed[CANDIDATE], per_seed[c], outcome, n_resamples, seed)
                            for c in planners if c != CANDIDATE},
            }
        out["agreement"][scope] = agreement
    return out


__all__ = ["AGREEMENT", "CANDIDATE", "CONFIDENCE", "LOWER_IS_BETTER", "OUTCOMES", "faults_study", "scopes_of",
           "seed_means"]
