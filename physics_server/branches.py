"""Plans and counterfactual branches of the point-mass world (the value study's action space).

A plan is S model steps of a scalar modulation alpha_1..alpha_S of the flocking law. alpha moves
the law along the one trade-off the utility u = task - 0.5 (1 - connectivity) - 2 collision sees:
the cohesion gain is multiplied by 2**alpha and the task gain by 2**-alpha (alpha > 0 holds the
swarm together at the cost of task progress, alpha < 0 the reverse; alpha = 0 is the nominal law).
The family is two segments of S / 2 steps, each at one of five levels: 25 plans, the zero plan
among them.

The score adds the plan's known costs to u: s(a) = u(a) - 0.01 mean_tau(alpha_tau^2) - 0.02 |alpha_1|.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarm_common.strict_keys import checked_fields

# Law gains in the simulator's packed order (physics_server.pointmass_step.pack_gains).
LAW_GAIN_NAMES: tuple[str, ...] = ("alignment", "cohesion", "separation", "cruise", "task")
_COHESION, _TASK = LAW_GAIN_NAMES.index("cohesion"), LAW_GAIN_NAMES.index("task")
EFFORT_COST = 0.01
"""Weight of mean_tau(alpha_tau^2) in the score."""
FIRST_ACTION_COST = 0.02
"""Weight of |alpha_1| in the score."""


@dataclass(frozen=True)
class PlanFamily:
    """The candidate plans: ``n_segments`` segments of ``segment_steps`` steps, each at one level."""

    levels: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)
    n_segments: int = 2
    segment_steps: int = 2

    def __post_init__(self) -> None:
        levels = tuple(float(v) for v in self.levels)
        if len(levels) < 1 or not all(np.isfinite(levels)) or 0.0 not in levels:
            raise ValueError(f"plan levels must be finite and include 0 (the nominal law), got {self.levels!r}")
        if len(set(levels)) != len(levels):
            raise ValueError(f"plan levels must be distinct, got {self.levels!r}")
        for name in ("n_segments", "segment_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"PlanFamily.{name} must be a positive int, got {value!r}")
        object.__setattr__(self, "levels", levels)

    @property
    def horizon(self) -> int:
        """Model steps of a plan (S)."""
        return self.n_segments * self.segment_steps

    @property
    def n_plans(self) -> int:
        """Number of plans (levels ** segments)."""
        return len(self.levels) ** self.n_segments

    def alphas(self) -> np.ndarray:
        """Every plan's modulation [P, S] float64; plan k's segment j has level digit j of k in
        base len(levels), most significant first (so the first segment varies slowest)."""
        digits = np.array(np.unravel_index(np.arange(self.n_plans), (len(self.levels),) * self.n_segments)).T  # [P, G]
        per_segment = np.asarray(self.levels)[digits]  # [P, G]
        return np.repeat(per_segment, self.segment_steps, axis=1)  # [P, S]

    @property
    def zero_plan(self) -> int:
        """Index of the plan with alpha = 0 throughout."""
        return int(np.flatnonzero(~self.alphas().any(axis=1))[0])

    def to_dict(self) -> dict:
        """Plain dict (levels as a list)."""
        return {"levels": list(self.levels), "n_segments": self.n_segments, "segment_steps": self.segment_steps}

    @classmethod
    def from_dict(cls, data: dict) -> "PlanFamily":
        """Build from a dict; unknown keys are an error."""
        kwargs = checked_fields(cls, data)
        if "levels" in kwargs:
            kwargs["levels"] = tuple(kwargs["levels"])
        return cls(**kwargs)


def plan_law_multipliers(alphas: np.ndarray) -> np.ndarray:
    """Multipliers of the five law gains: alphas [..., S] -> [..., S, 5] (cohesion 2**a, task 2**-a)."""
    alphas = np.asarray(alphas, dtype=np.float64)
    out = np.ones(alphas.shape + (len(LAW_GAIN_NAMES),))  # [..., S, 5]
    out[..., _COHESION] = np.exp2(alphas)
    out[..., _TASK] = np.exp2(-alphas)
    return out


def plan_costs(alphas: np.ndarray) -> np.ndarray:
    """Known cost of each plan: alphas [..., S] -> [...] = 0.01 mean(alpha^2) + 0.02 |alpha_1|."""
    alphas = np.asarray(alphas, dtype=np.float64)
    return EFFORT_COST * np.mean(alphas ** 2, axis=-1) + FIRST_ACTION_COST * np.abs(alphas[..., 0])


def plan_scores(utility: np.ndarray, alphas: np.ndarray) -> np.ndarray:
    """s(a) = u(a) - plan_costs(a): utility [..., P], alphas [P, S] (or [..., P, S]) -> [..., P]."""
    return np.asarray(utility, dtype=np.float64) - plan_costs(alphas)
