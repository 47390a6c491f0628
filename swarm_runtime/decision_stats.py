"""Decision agreement of receiver-local planners: how often the robots, each planning on its own
memory, chose the same plan.

At a replanning step the robots counted are those that replanned (a skipped step plans nothing)
while active; a step counts with at least two of them.

- all-receiver first-action agreement: the share of counted steps at which every counted robot
  chose the same plan;
- pairwise plan disagreement: per counted step, the share of pairs of counted robots whose plans
  differ, averaged over the counted steps.
"""

from __future__ import annotations

import numpy as np

from swarm_runtime.decision_log import NO_PLAN


def per_step_agreement(plan_index: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """plan_index [T, N] (-1: no decision), active [T, N] bool -> (every counted robot agreed [S]
    bool, pairwise disagreement [S] float, decisions counted) over the S counted steps."""
    agree, disagree, decisions = [], [], 0
    for t in range(plan_index.shape[0]):
        chosen = plan_index[t][(plan_index[t] != NO_PLAN) & active[t]]  # [m]
        decisions += int(chosen.size)
        m = chosen.size
        if m < 2:
            continue
        counts = np.bincount(chosen)
        same_pairs = float((counts * (counts - 1)).sum()) / 2.0
        agree.append(bool(counts.max() == m))
        disagree.append(1.0 - same_pairs / (m * (m - 1) / 2.0))
    return np.asarray(agree, dtype=bool), np.asarray(disagree, dtype=np.float64), decisions


def agreement_figures(agree: np.ndarray, disagree: np.ndarray, decisions: int) -> dict:
    """The summary's figures of the counted steps (None where no step counted)."""
    return {"decisions": decisions, "replans_counted": int(agree.size),
            "all_agree": float(agree.mean()) if agree.size else None,
            "pairwise_disagreement": float(disagree.mean()) if disagree.size else None}


def decision_agreement(plan_index: np.ndarray, active: np.ndarray) -> tuple[list[dict], dict]:
    """plan_index [E, T, N], active [E, T, N] -> (per-episode figures, figures over every episode)."""
    episodes, agree_all, disagree_all, total = [], [], [], 0
    for e in range(plan_index.shape[0]):
        agree, disagree, decisions = per_step_agreement(plan_index[e], active[e])
        episodes.append(agreement_figures(agree, disagree, decisions))
        agree_all.append(agree)
        disagree_all.append(disagree)
        total += decisions
    overall = agreement_figures(np.concatenate(agree_all) if agree_all else np.zeros(0, bool),
                                np.concatenate(disagree_all) if disagree_all else np.zeros(0), total)
    return episodes, overall


def format_agreement(d: dict) -> str:
    """One summary line's figures (the caller names the episode or "overall")."""
    if d["all_agree"] is None:
        return f"{d['decisions']} plan decisions, no replanning step with two or more active deciding robots"
    return (f"{d['decisions']} plan decisions; all-receiver agreement {100 * d['all_agree']:.1f} % of "
            f"{d['replans_counted']} replanning steps (every active robot chose the same plan); pairwise "
            f"disagreement {100 * d['pairwise_disagreement']:.1f} % (share of active robot pairs choosing "
            f"different plans, mean over those steps)")
