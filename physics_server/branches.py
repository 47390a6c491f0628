"""Plans and counterfactual branches of the point-mass world (the value study's action space).

Two kinds of plan family, each with ``alphas()``, ``law_multipliers()`` [P, S, 5], ``horizon`` S,
``n_plans`` P, ``zero_plan``, ``costs()`` and ``to_dict()`` / ``from_dict`` (``kind`` tells them apart;
``family_from_dict`` dispatches on it):

- ``PlanFamily`` ("sequence", the value study): S model steps of a scalar modulation
  alpha_1..alpha_S of the flocking law. alpha moves the law along the one trade-off the utility
  u = task - 0.5 (1 - connectivity) - 2 collision sees: the cohesion gain is multiplied by
  2**alpha and the task gain by 2**-alpha (alpha > 0 holds the swarm together at the cost of task
  progress, alpha < 0 the reverse; alpha = 0 is the nominal law). The family is two segments of
  S / 2 steps, each at one of five levels: 25 plans, the zero plan among them. alphas [P, S].
- ``PlanGrid`` ("grid", the closed-loop planner): every (a_coh, a_cru) pair of five levels each,
  held for S = hold_steps steps: the cohesion gain times 2**a_coh, the cruise gain times 2**a_cru.
  alphas [P, S, 2] (axes cohesion, cruise).

The score adds the plan's known costs to u. For alphas [..., S, A] (A axes; a sequence plan is
A = 1): s(a) = u(a) - 0.01 mean_tau(sum_k alpha_tau,k^2) - 0.02 sum_k |alpha_1,k|, which for a
sequence plan is u(a) - 0.01 mean_tau(alpha_tau^2) - 0.02 |alpha_1| (``plan_costs``).

A branch (``simulate_branches``) is one plan rolled out for S steps from the exact simulator state
at a context frame of an episode, with that episode's own draws (noise, kicks, drop-outs, graph,
regime schedule): the branches of one context share common random numbers and differ only by the
plan, and the zero plan's branch is the episode itself. See docs/branches.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from physics_server.collective import collective_state, utility
from physics_server.flocking import NOMINAL_GAINS, FlockingGains
from physics_server.pointmass import EpisodeBatch, PointMassConfig, draw_rows, run_rows
from swarm_common.strict_keys import checked_fields

# Law gains in the simulator's packed order (physics_server.pointmass_step.pack_gains).
LAW_GAIN_NAMES: tuple[str, ...] = ("alignment", "cohesion", "separation", "cruise", "task")
_COHESION, _CRUISE, _TASK = (LAW_GAIN_NAMES.index(n) for n in ("cohesion", "cruise", "task"))
EFFORT_COST = 0.01
"""Weight of mean_tau(alpha_tau^2) in the score."""
FIRST_ACTION_COST = 0.02
"""Weight of |alpha_1| in the score."""
HISTORY_FRAMES = 16
"""Frames of history a robot has seen at a context frame (the model's window): the first usable
context frame is HISTORY_FRAMES - 1."""


@dataclass(frozen=True)
class PlanFamily:
    """The candidate plans: ``n_segments`` segments of ``segment_steps`` steps, each at one level."""

    levels: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)
    n_segments: int = 2
    segment_steps: int = 2

    KIND: ClassVar[str] = "sequence"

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

    def law_multipliers(self) -> np.ndarray:
        """Multipliers of the five law gains of every plan and step [P, S, 5] (``plan_law_multipliers``)."""
        return plan_law_multipliers(self.alphas())

    def costs(self) -> np.ndarray:
        """Known cost of every plan [P] (``plan_costs``)."""
        return plan_costs(self.alphas())

    def to_dict(self) -> dict:
        """Plain dict (levels as a list) with ``kind`` "sequence"."""
        return {"kind": self.KIND, "levels": list(self.levels), "n_segments": self.n_segments,
                "segment_steps": self.segment_steps}

    @classmethod
    def from_dict(cls, data: dict) -> "PlanFamily":
        """Build from a dict (``kind`` "sequence" optional); unknown keys are an error."""
        data = dict(data)
        kind = data.pop("kind", cls.KIND)
        if kind != cls.KIND:
            raise ValueError(f"not a sequence plan family (kind {kind!r})")
        kwargs = checked_fields(cls, data)
        if "levels" in kwargs:
            kwargs["levels"] = tuple(kwargs["levels"])
        return cls(**kwargs)


@dataclass(frozen=True)
class PlanGrid:
    """Closed-loop plans: every (cohesion level, cruise level) pair, held for ``hold_steps`` model steps.

    A plan multiplies the nominal cohesion gain by 2**a_coh and the cruise gain by 2**a_cru; the
    (0, 0) plan is the nominal law. A robot executes the first steps of its plan and replans.
    """

    cohesion_levels: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)
    cruise_levels: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)
    hold_steps: int = 8

    AXES: ClassVar[tuple[str, ...]] = ("cohesion", "cruise")
    KIND: ClassVar[str] = "grid"

    def __post_init__(self) -> None:
        for name in ("cohesion_levels", "cruise_levels"):
            levels = tuple(float(v) for v in getattr(self, name))
            if not levels or not all(np.isfinite(levels)) or 0.0 not in levels or len(set(levels)) != len(levels):
                raise ValueError(f"PlanGrid.{name} must be distinct finite numbers including 0, got {getattr(self, name)!r}")
            object.__setattr__(self, name, levels)
        if not isinstance(self.hold_steps, int) or isinstance(self.hold_steps, bool) or self.hold_steps < 1:
            raise ValueError(f"PlanGrid.hold_steps must be a positive int, got {self.hold_steps!r}")

    @property
    def horizon(self) -> int:
        """Model steps a plan is held for (S)."""
        return self.hold_steps

    @property
    def n_plans(self) -> int:
        return len(self.cohesion_levels) * len(self.cruise_levels)

    def levels(self) -> np.ndarray:
        """(a_coh, a_cru) of every plan [P, 2] float64; the cohesion level varies slowest."""
        coh, cru = np.meshgrid(self.cohesion_levels, self.cruise_levels, indexing="ij")
        return np.stack([coh.ravel(), cru.ravel()], axis=-1)

    def alphas(self) -> np.ndarray:
        """Every plan's modulation per step [P, S, 2] float64 (constant over the hold)."""
        return np.repeat(self.levels()[:, None, :], self.hold_steps, axis=1)

    @property
    def zero_plan(self) -> int:
        return int(np.flatnonzero(~self.levels().any(axis=1))[0])

    def law_multipliers(self) -> np.ndarray:
        """Multipliers of the five law gains of every plan and step [P, S, 5]."""
        alphas = self.alphas()
        out = np.ones(alphas.shape[:2] + (len(LAW_GAIN_NAMES),))
        out[..., _COHESION] = np.exp2(alphas[..., 0])
        out[..., _CRUISE] = np.exp2(alphas[..., 1])
        return out

    def costs(self) -> np.ndarray:
        """Known cost of every plan [P] (``plan_costs`` of its [P, S, 2] alphas)."""
        return plan_costs(self.alphas())

    def gains(self, plan: int, nominal: FlockingGains = NOMINAL_GAINS) -> FlockingGains:
        """The flocking gains a robot executes under ``plan`` (nominal gains times its multipliers)."""
        if not 0 <= int(plan) < self.n_plans:
            raise ValueError(f"plan index {plan} is outside the grid's {self.n_plans} plans")
        a_coh, a_cru = self.levels()[int(plan)]
        return dataclasses.replace(nominal, cohesion=float(nominal.cohesion * 2.0 ** a_coh),
                                   cruise=float(nominal.cruise * 2.0 ** a_cru))

    def to_dict(self) -> dict:
        return {"kind": self.KIND, "cohesion_levels": list(self.cohesion_levels),
                "cruise_levels": list(self.cruise_levels), "hold_steps": self.hold_steps}

    @classmethod
    def from_dict(cls, data: dict) -> "PlanGrid":
        """Build from a dict (``kind`` "grid" optional); unknown keys are an error."""
        data = dict(data)
        kind = data.pop("kind", cls.KIND)
        if kind != cls.KIND:
            raise ValueError(f"not a plan grid (kind {kind!r})")
        kwargs = checked_fields(cls, data)
        for name in ("cohesion_levels", "cruise_levels"):
            if name in kwargs:
                kwargs[name] = tuple(kwargs[name])
        return cls(**kwargs)


PLAN_KINDS: dict[str, type] = {PlanFamily.KIND: PlanFamily, PlanGrid.KIND: PlanGrid}
"""Plan family class of each ``kind``."""


def family_from_dict(data: dict) -> PlanFamily | PlanGrid:
    """The family a dict describes: ``kind`` "sequence" (or no kind) a PlanFamily, "grid" a PlanGrid;
    ValueError (one line) on an unknown kind or key."""
    if not isinstance(data, dict):
        raise ValueError(f"a plan family must be a dict, got {type(data).__name__}")
    kind = data.get("kind", PlanFamily.KIND)
    if kind not in PLAN_KINDS:
        raise ValueError(f"unknown plan family kind {kind!r} (known: {', '.join(PLAN_KINDS)})")
    return PLAN_KINDS[kind].from_dict(data)


def plan_law_multipliers(alphas: np.ndarray) -> np.ndarray:
    """Multipliers of the five law gains: alphas [..., S] -> [..., S, 5] (cohesion 2**a, task 2**-a)."""
    alphas = np.asarray(alphas, dtype=np.float64)
    out = np.ones(alphas.shape + (len(LAW_GAIN_NAMES),))  # [..., S, 5]
    out[..., _COHESION] = np.exp2(alphas)
    out[..., _TASK] = np.exp2(-alphas)
    return out


def plan_costs(alphas: np.ndarray) -> np.ndarray:
    """Known cost of each plan: 0.01 mean_tau(sum_k alpha_tau,k^2) + 0.02 sum_k |alpha_1,k|.

    alphas [S] or [P, S] (a sequence plan: one axis) -> [] or [P]; alphas [..., P, S, A] (three or
    more dimensions: A axes per step, a grid) -> [..., P]. The number of dimensions tells the two
    apart, so sequence plans come at most two-dimensional.
    """
    alphas = np.asarray(alphas, dtype=np.float64)
    if alphas.ndim == 0:
        raise ValueError("plan alphas need at least a step axis, got a scalar")
    per_axis = alphas[..., None] if alphas.ndim <= 2 else alphas  # [..., S, A]
    return (EFFORT_COST * np.mean(np.sum(per_axis ** 2, axis=-1), axis=-1)
            + FIRST_ACTION_COST * np.sum(np.abs(per_axis[..., 0, :]), axis=-1))


def plan_scores(utility: np.ndarray, alphas: np.ndarray) -> np.ndarray:
    """s(a) = u(a) - plan_costs(a): utility [..., P], alphas [P, S] or [..., P, S, A] -> [..., P]."""
    return np.asarray(utility, dtype=np.float64) - plan_costs(alphas)


@dataclass
class Branches:
    """Every plan's branch at each context frame of one episode: C contexts, P plans, S steps.

    Frames are stored as in EpisodeBatch (frame t = the state before step t): branch step s holds
    frame t_c + 1 + s, the state after the plan's first s + 1 steps.
    """

    context_frames: np.ndarray  # [C] int64, t_c: the last frame a robot has observed
    alphas: np.ndarray          # [P, S] (PlanFamily) or [P, S, 2] (PlanGrid) float64, family.alphas()
    positions: np.ndarray       # [C, P, S, N, 2] float32
    velocities: np.ndarray      # [C, P, S, N, 2] float32
    task_vectors: np.ndarray    # [C, P, S, N, 2] float32 (0 for inactive robots)
    active: np.ndarray          # [C, P, S, N] bool
    adjacency: np.ndarray       # [C, P, S, N, N] bool
    labels: np.ndarray          # [C, P, S, 10] float32, collective_state of each branch frame
    utility: np.ndarray         # [C, P] float64, utility of the last frame t_c + S
    score: np.ndarray           # [C, P] float64, plan_scores(utility, alphas)


def check_context_frames(context_frames, *, steps: int, horizon: int,
                         context: int = HISTORY_FRAMES) -> np.ndarray:
    """The context frames as int64 [C]; ValueError (one line) unless each t_c satisfies
    context - 1 <= t_c <= steps - 1 - horizon (a full history before, a full plan after)."""
    frames = np.asarray(context_frames)
    if frames.ndim != 1 or frames.size == 0 or not np.issubdtype(frames.dtype, np.integer):
        raise ValueError(f"context_frames must be a non-empty 1-D array of integers, got {context_frames!r}")
    lo, hi = context - 1, steps - 1 - horizon
    bad = frames[(frames < lo) | (frames > hi)]
    if bad.size:
        raise ValueError(f"context frame {int(bad[0])} does not fit: need {lo} <= t_c <= {hi} "
                         f"({context} frames of history, {horizon}-step plans, {steps}-frame episodes)")
    return frames.astype(np.int64)


def simulate_branches(cfg: PointMassConfig, *, task: str, n_robots: int, graph: str,
                      rng: np.random.Generator, context_frames, family: PlanFamily | PlanGrid,
                      context: int = HISTORY_FRAMES) -> tuple[EpisodeBatch, Branches]:
    """One episode (exactly ``simulate(cfg, ..., n_episodes=1, rng=rng)``) and its branches.

    At each context frame t_c, all P plans run as one batch of P rows from the episode's exact
    float64 state before step t_c, with the episode's draws, the law gains of frames
    t_c .. t_c + S - 1 multiplied by ``family.law_multipliers()``.
    """
    horizon = family.horizon
    frames = check_context_frames(context_frames, steps=cfg.steps, horizon=horizon, context=context)
    rows = draw_rows(cfg, task=task, n_robots=n_robots, graph=graph, rngs=[rng])
    run = run_rows(rows, rows.initial_state(), 0, cfg.steps, rows.law_schedule,
                   snapshot_frames=tuple(int(t) for t in frames))
    base = rows.episode_batch(run)
    alphas = family.alphas()  # [P, S] or [P, S, 2]
    n_plans, n_ctx, n = len(alphas), len(frames), n_robots
    plan_rows = rows.repeat(0, n_plans)  # P rows with the episode's draws
    multipliers = family.law_multipliers().transpose(1, 2, 0)[..., None]  # [S, 5, P, 1]
    state = np.empty((n_ctx, n_plans, horizon, n, 4), dtype=np.float32)
    task_vectors = np.empty((n_ctx, n_plans, horizon, n, 2), dtype=np.float32)
    active = np.empty((n_ctx, n_plans, horizon, n), dtype=bool)
    adjacency = np.empty((n_ctx, n_plans, horizon, n, n), dtype=bool)
    for c, t_c in enumerate(int(t) for t in frames):
        law = plan_rows.law_schedule.copy()  # [T, 5, P, 1]
        law[t_c:t_c + horizon] *= multipliers
        start = np.ascontiguousarray(np.repeat(run.snapshots[t_c], n_plans, axis=1))  # [4, P, N]
        branch = run_rows(plan_rows, start, t_c, t_c + horizon + 1, law)  # frames t_c .. t_c + S
        after = slice(t_c + 1, t_c + horizon + 1)
        state[c], task_vectors[c] = branch.state[:, 1:], branch.task_vectors[:, 1:]
        active[c] = plan_rows.active[:, after]
        adjacency[c] = (branch.adjacency[:, 1:] if branch.adjacency is not None
                        else plan_rows.static_adjacency(after))
    positions, velocities = np.ascontiguousarray(state[..., :2]), np.ascontiguousarray(state[..., 2:])
    labels = collective_state(positions, velocities, active, task_vectors, task)  # [C, P, S, 10]
    last_utility = utility(labels[:, :, -1].astype(np.float64))  # [C, P]
    return base, Branches(context_frames=frames, alphas=alphas, positions=positions,
                          velocities=velocities, task_vectors=task_vectors, active=active,
                          adjacency=adjacency, labels=labels, utility=last_utility,
                          score=plan_scores(last_utility, alphas))
