"""Batched 2-D point-mass swarm: episodes x robots, numpy, vectorised over both.

Dynamics per model step (dt = 0.1 s), for every active robot, in the normalised frame:

    a    = flocking_acceleration(neighbours from the communication graph, separation from the
           n_avoid nearest sensed robots, task vector, episode gains) + wall containment
    v'   = clip_norm(v + dt a + kick + process_noise * xi,  V_MAX),   xi ~ N(0, I)
    p'   = p + dt V_REF v',   then clipped to [0, 1]^2 (the outward velocity component is zeroed)

Inactive robots are frozen (v = 0), have no edges, are not sensed and are excluded from labels.
Frame t of an episode stores the state before step t; labels[t] = collective_state(frame t).
Randomised per episode (all from the caller's Generator, episode after episode; or one Generator
per episode with ``simulate_episodes``): initial layout (flock / mill / split / scatter) with its
gain scales, gains (uniform in the configured ranges, or exactly nominal with nominal_gain_prob),
task gain (task's range), targets, the small-world graph, robot dropouts (and rejoins) and
velocity kicks to a random subset of robots. See docs/world.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
from scipy.sparse import csr_matrix

from physics_server.collective import collective_state
from physics_server.flocking import (A_MAX, L_ARRIVE, L_COH, R_SEP, V_CRUISE, W_SEP_MAX,
                                     FlockingGains, arena_containment_acceleration,
                                     flocking_acceleration)
from physics_server.graphs import KNN_K, MAX_DEGREE, get_graph, mutual_from_nearest, neighbour_slots
from physics_server.observation import build_observation
from physics_server.tasks import get_task
from physics_server.units import DT, EPISODE_STEPS, V_MAX, V_REF

LAYOUTS: tuple[str, ...] = ("flock", "mill", "split", "scatter")
LAYOUT_GAIN_SCALES: dict[str, tuple[float, float, float, float, float]] = {
    # multipliers of the drawn (alignment, cohesion, separation, cruise, task) gains
    "flock": (1.0, 1.0, 1.0, 1.0, 1.0),
    "mill": (0.0, 1.5, 1.0, 1.5, 0.0),      # self-propulsion + attraction, no alignment -> mills
    "split": (1.0, 0.3, 1.0, 1.0, 0.5),     # weak cohesion lets the two halves separate
    "scatter": (1.0, 0.5, 1.0, 1.0, 1.0),   # spread-out start, weaker cohesion
}
"""Why: each layout is paired with gains that let its regime (flocking, milling, fragmenting,
losing connectivity) develop; nominal-gain episodes keep the nominal law gains unscaled."""


@dataclass(frozen=True)
class PointMassConfig:
    """Configuration of the point-mass world (paper defaults). Ranges are (low, high) uniform."""

    steps: int = EPISODE_STEPS
    dt: float = DT
    process_noise: float = 0.02          # std of the velocity noise added per step
    alignment_range: tuple[float, float] = (0.2, 1.6)
    cohesion_range: tuple[float, float] = (0.02, 0.5)
    separation_range: tuple[float, float] = (1.0, 2.6)
    cruise_range: tuple[float, float] = (0.2, 0.9)
    nominal_gain_prob: float = 0.2       # episodes that use exactly (0.9, 0.12, 1.8, 0.55)
    layout_weights: tuple[float, float, float, float] = (0.3, 0.3, 0.2, 0.2)  # LAYOUTS order
    initial_speed_range: tuple[float, float] = (0.5, 1.2)
    layout_spacing: float = 0.07         # arena units between robots in a compact layout
    dropout_episode_prob: float = 0.4    # episodes in which robots drop out
    dropout_max_fraction: float = 0.3    # at most this fraction of robots drops out
    rejoin_prob: float = 0.3             # a dropped robot comes back later with this probability
    kick_episode_prob: float = 0.5       # episodes with velocity kicks
    kick_max_count: int = 2              # kicks per kicked episode: 1..kick_max_count
    kick_fraction_range: tuple[float, float] = (0.2, 0.6)  # fraction of robots kicked together
    kick_speed_range: tuple[float, float] = (0.8, 2.0)     # kick magnitude, normalised speed
    n_avoid: int = 4                     # nearest sensed robots used for separation

    def __post_init__(self) -> None:
        if self.steps < 1 or self.dt <= 0 or self.process_noise < 0:
            raise ValueError("steps must be >= 1, dt > 0 and process_noise >= 0")
        for name in ("alignment_range", "cohesion_range", "separation_range", "cruise_range",
                     "initial_speed_range", "kick_fraction_range", "kick_speed_range"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must satisfy 0 <= low <= high, got {(lo, hi)}")
        for name in ("nominal_gain_prob", "dropout_episode_prob", "dropout_max_fraction",
                     "rejoin_prob", "kick_episode_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if len(self.layout_weights) != len(LAYOUTS) or min(self.layout_weights) < 0 \
                or sum(self.layout_weights) <= 0:
            raise ValueError(f"layout_weights needs {len(LAYOUTS)} non-negative weights {LAYOUTS}")
        if self.n_avoid < 0 or self.kick_max_count < 1:
            raise ValueError("n_avoid must be >= 0 and kick_max_count >= 1")

    @classmethod
    def from_dict(cls, values: dict) -> "PointMassConfig":
        """Build from a mapping (lists become tuples); unknown keys are an error."""
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValueError(f"unknown PointMassConfig key(s) {unknown}; known: {sorted(known)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})

    def to_dict(self) -> dict:
        """Plain-dict form (round-trips through from_dict)."""
        return asdict(self)


@dataclass
class EpisodeBatch:
    """E episodes of T frames and N robots (fields and dtypes as in docs/contracts.md)."""

    positions: np.ndarray     # [E, T, N, 2] float32
    velocities: np.ndarray    # [E, T, N, 2] float32
    task_vectors: np.ndarray  # [E, T, N, 2] float32 (0 for inactive robots)
    active: np.ndarray        # [E, T, N] bool
    adjacency: np.ndarray     # [E, T, N, N] bool
    targets: np.ndarray       # [E, N, 2] float32 (NaN for flocking)
    labels: np.ndarray        # [E, T, 10] float32
    gains: np.ndarray         # [E, 4] float32 (alignment, cohesion, separation, cruise)

    def observations(self) -> np.ndarray:
        """Observations [E, T, N, 10] float32 (physics_server.observation)."""
        return build_observation(self.positions, self.velocities, self.task_vectors, self.active)


def pair_distances2(pos: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Squared distances [E, N, N] between active robots; inf for self pairs and inactive robots."""
    n = active.shape[-1]
    d2 = ((pos[:, None, :, 0] - pos[:, :, None, 0]) ** 2
          + (pos[:, None, :, 1] - pos[:, :, None, 1]) ** 2)  # [E, N, N]
    valid = active[:, :, None] & active[:, None, :] & ~np.eye(n, dtype=bool)  # [E, N, N]
    return np.where(valid, d2, np.inf)


def nearest_slots(dist2: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices [E, N, M] and mask [E, N, M] of each robot's m nearest robots (any order).

    dist2 from ``pair_distances2``; slots beyond the available robots have mask False.
    """
    m = min(m, dist2.shape[-1] - 1)
    if m <= 0:
        empty = np.zeros(dist2.shape[:-1] + (0,), dtype=np.int64)
        return empty, empty.astype(bool)
    idx = np.argpartition(dist2, m - 1, axis=-1)[..., :m]  # [E, N, M]
    return idx, np.take_along_axis(dist2, idx, axis=-1) < np.inf


def slot_acceleration(pos: np.ndarray, vel: np.ndarray, task_vec: np.ndarray,
                      nbr_idx: np.ndarray, nbr_mask: np.ndarray, avoid_idx: np.ndarray,
                      avoid_mask: np.ndarray, gains: FlockingGains) -> np.ndarray:
    """Flocking law [E, N, 2] from neighbour slots [E, N, K] and separation slots [E, N, M]."""
    n_ep, n = pos.shape[:2]
    offset = (np.arange(n_ep) * n)[:, None, None]  # [E, 1, 1]; flat gathers are cheaper
    flat_pos, flat_vel = pos.reshape(-1, 2), vel.reshape(-1, 2)  # [E*N, 2]
    rel_pos = flat_pos[nbr_idx + offset] - pos[:, :, None, :]  # [E, N, K, 2]
    rel_vel = flat_vel[nbr_idx + offset] - vel[:, :, None, :]  # [E, N, K, 2]
    avoid_rel = flat_pos[avoid_idx + offset] - pos[:, :, None, :]  # [E, N, M, 2]
    return flocking_acceleration(rel_pos, rel_vel, nbr_mask, vel, task_vec, gains,
                                 avoid_rel_pos=avoid_rel, avoid_mask=avoid_mask)


def swarm_acceleration(pos: np.ndarray, vel: np.ndarray, task_vec: np.ndarray,
                       active: np.ndarray, adjacency: np.ndarray, gains: FlockingGains,
                       n_avoid: int) -> np.ndarray:
    """Flocking-law acceleration of every robot [E, N, 2] (without the wall term).

    pos, vel, task_vec: [E, N, 2]; active: [E, N]; adjacency: [E, N, N] (active robots only);
    gains broadcast to [E, N]. Neighbour tensors are gathered from the adjacency (K = MAX_DEGREE
    slots); separation uses the n_avoid nearest active robots. A single robot calling
    flocking_acceleration with its own neighbours and nearest robots gets the same row.
    """
    idx, mask = neighbour_slots(adjacency, MAX_DEGREE)  # [E, N, K]
    avoid_idx, avoid_mask = nearest_slots(pair_distances2(pos, active), n_avoid)  # [E, N, M]
    return slot_acceleration(pos, vel, task_vec, idx, mask, avoid_idx, avoid_mask, gains)


def integrate(pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, active: np.ndarray,
              active_next: np.ndarray, impulse: np.ndarray,
              dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Apply the law acceleration acc [E, N, 2] plus walls, impulse, limits: (pos', vel').

    impulse [E, N, 2] is added to the velocity (kicks + process noise). Robots inactive now or
    at the next frame stop (v' = 0); positions are clipped to the arena and the velocity of a
    robot that hit a wall is zeroed.
    """
    vel = vel + dt * (acc + arena_containment_acceleration(pos)) + impulse  # [E, N, 2]
    speed = np.sqrt((vel ** 2).sum(axis=-1, keepdims=True))  # [E, N, 1]
    vel = vel * np.minimum(1.0, V_MAX / np.maximum(speed, 1e-9))
    vel = np.where((active & active_next)[..., None], vel, 0.0)  # dropped robots stop
    pos = pos + dt * V_REF * vel
    outside = (pos < 0.0) | (pos > 1.0)  # [E, N, 2]
    return np.clip(pos, 0.0, 1.0), np.where(outside, 0.0, vel)


def advance(pos: np.ndarray, vel: np.ndarray, task_vec: np.ndarray, active: np.ndarray,
            active_next: np.ndarray, adjacency: np.ndarray, gains: FlockingGains,
            impulse: np.ndarray, dt: float, n_avoid: int) -> tuple[np.ndarray, np.ndarray]:
    """One model step of every robot from an adjacency [E, N, N]: returns (pos', vel') [E, N, 2].

    Runs the simulator's ``fast_step``; equals ``integrate(swarm_acceleration(...))`` (the
    slot formulation of the law) to float rounding.
    """
    n_ep, n = active.shape
    idx, mask = neighbour_slots(adjacency, MAX_DEGREE)  # [E, N, K]
    nbr_flat = (idx + (np.arange(n_ep) * n)[:, None, None]).reshape(n_ep * n, -1)  # [E*N, K]
    state = np.ascontiguousarray(np.moveaxis(np.concatenate([pos, vel], axis=-1), -1, 0),
                                 dtype=np.float64)  # [4, E, N]
    pairs = pair_geometry(state[0], state[1], active)
    out = fast_step(state, np.moveaxis(task_vec, -1, 0), active, active_next,
                    neighbour_mean(nbr_flat, mask.reshape(n_ep * n, -1)), pack_gains(gains),
                    np.moveaxis(impulse, -1, 0), pairs, dt, n_avoid)  # [4, E, N]
    return np.moveaxis(out[:2], 0, -1), np.moveaxis(out[2:], 0, -1)


def pack_gains(gains: FlockingGains) -> np.ndarray:
    """The five law gains (alignment, cohesion, separation, cruise, task) stacked on a first axis
    [5, ...], each gain broadcast to the others' shape (e.g. [E, 1] -> [5, E, 1])."""
    return np.stack(np.broadcast_arrays(*(np.asarray(g, dtype=np.float64) for g in
                                          (gains.alignment, gains.cohesion, gains.separation,
                                           gains.cruise, gains.task))))


_FAR = 1.0e3   # inactive robots are parked this far apart: never close, never anyone's nearest
_SENSED_D2 = 100.0  # squared distances below this are between two active robots (arena is 1x1)


def pair_workspace(n_ep: int, n: int) -> tuple[np.ndarray, ...]:
    """Buffers for ``pair_geometry``: three float [E, N, N] and one float [E, N]."""
    return tuple(np.empty((n_ep, n, n)) for _ in range(3)) + (np.empty((n_ep, n)),)


def pair_geometry(px: np.ndarray, py: np.ndarray, act: np.ndarray,
                  work: tuple | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """dx, dy, d2 [E, N, N] (robot j minus robot i) from px, py, act [E, N].

    Inactive robots are parked far apart (x = _FAR * (1 + index)) and the diagonal of d2 is inf,
    so ``d2 < r^2`` with r < 1 only holds between two different active robots and no pair mask
    is needed. ``work``: optional ``pair_workspace`` buffers reused every step. Why: fresh
    [E, N, N] arrays of a few 100 kB are mmapped and page-faulted on every step, which cost
    about 5x the arithmetic itself.
    """
    n_ep, n = px.shape
    dx, dy, d2, parked = work if work is not None else pair_workspace(n_ep, n)
    np.copyto(parked, px)
    if not act.all():
        np.copyto(parked, np.broadcast_to(_FAR * (1.0 + np.arange(n)), px.shape), where=~act)
    np.subtract(parked[:, None, :], parked[:, :, None], out=dx)  # [E, N, N]
    np.subtract(py[:, None, :], py[:, :, None], out=dy)  # [E, N, N]
    np.multiply(dx, dx, out=d2)
    d2 += dy * dy
    d2.reshape(n_ep, n * n)[:, ::n + 1] = np.inf  # no self pairs
    return dx, dy, d2


def separation_pairs(dx: np.ndarray, dy: np.ndarray, d2: np.ndarray,
                     n_avoid: int) -> tuple[np.ndarray, np.ndarray]:
    """Separation push (unit gain) [E, N] x and y from ``pair_geometry``, summed over pairs only.

    Equals ``flocking.separation_term`` over each robot's n_avoid nearest active robots: the
    kernel is zero beyond R_SEP, so only pairs closer than R_SEP matter, and a robot with at most
    n_avoid of those has all of them among its n_avoid nearest. Only robots with more close
    robots than n_avoid need a partial sort (rare); the few close pairs are summed with bincount.
    """
    n_ep, n = d2.shape[:2]
    if n_avoid <= 0:
        return np.zeros((n_ep, n)), np.zeros((n_ep, n))
    pair = np.flatnonzero(d2 < R_SEP * R_SEP)  # [P] flat (e, i, j) of close pairs
    robot = pair // n  # [P] flat e * N + i
    crowded = np.bincount(robot, minlength=n_ep * n) > n_avoid  # [E*N]
    if crowded.any():  # keep only the n_avoid nearest of each crowded robot
        rows = np.flatnonzero(crowded)  # [R]
        near = np.argpartition(d2.reshape(n_ep * n, n)[rows], n_avoid - 1, axis=-1)[:, :n_avoid]
        keep = np.ones(n_ep * n * n, dtype=bool)
        keep.reshape(n_ep * n, n)[rows] = False
        keep[(rows[:, None] * n + near).ravel()] = True  # [R, M] nearest of the crowded rows
        pair = pair[keep[pair]]
        robot = pair // n
    dist = np.maximum(np.sqrt(np.take(d2, pair)), 1e-9)  # [P]
    weight = np.minimum(np.maximum(R_SEP / dist - 1.0, 0.0), W_SEP_MAX) / dist  # [P] (= clip)
    sep_x = -np.bincount(robot, weights=weight * np.take(dx, pair), minlength=n_ep * n)  # [E*N]
    sep_y = -np.bincount(robot, weights=weight * np.take(dy, pair), minlength=n_ep * n)  # [E*N]
    return sep_x.reshape(n_ep, n), sep_y.reshape(n_ep, n)


def neighbour_mean(nbr_flat: np.ndarray, nbr_mask: np.ndarray) -> tuple[csr_matrix, np.ndarray]:
    """Sparse averaging operator [E*N, E*N] over each robot's masked neighbour slots, and the
    row sums [E*N] (1 for a robot with neighbours, 0 without).

    nbr_flat: [E*N, K] flat robot indices e * N + j; nbr_mask: [E*N, K]. (op @ x)[r] is the mean
    of x over robot r's neighbours (0 without neighbours). Why: one C sparse product instead of
    gathering [E*N, K, 4] neighbour copies.
    """
    rows, k = nbr_flat.shape
    weight = nbr_mask / np.maximum(nbr_mask.sum(axis=-1, keepdims=True), 1.0)  # [E*N, K]
    op = csr_matrix((weight.ravel(), nbr_flat.ravel(), np.arange(0, rows * k + 1, k)),
                    shape=(rows, rows))
    return op, weight.sum(axis=-1)


def fast_step(state: np.ndarray, q: np.ndarray, act: np.ndarray, act_next: np.ndarray,
              nbr_op: tuple[csr_matrix, np.ndarray], gains: np.ndarray, impulse: np.ndarray, pairs: tuple,
              dt: float, n_avoid: int) -> np.ndarray:
    """One model step of every robot (law + walls + integration) on x / y planes: -> state'.

    state: [4, E, N] planes (x, y, vx, vy); q: [2, E, N] task vectors; act, act_next: [E, N];
    nbr_op: ``neighbour_mean`` (operator, row sums) of the step's graph; gains: ``pack_gains`` [5, E, 1] (or
    [5, E, N]); impulse: [2, E, N]; pairs: ``pair_geometry`` of the state. Same dynamics as
    ``integrate(swarm_acceleration(...))`` to float rounding. Why planes: ~50 numpy calls per
    step on contiguous [E, N] arrays instead of generic [..., K, 2] broadcasting and gathers.
    """
    n_ep, n = act.shape
    px, py, vx, vy = state  # [E, N] each
    op, has_nbr = nbr_op  # [E*N, E*N], [E*N]
    mean = (op @ state.reshape(4, -1).T).T - state.reshape(4, -1) * has_nbr  # [4, E*N]
    mean = mean.reshape(4, n_ep, n)  # neighbour mean minus own (p, v)
    sep_x, sep_y = separation_pairs(*pairs, n_avoid)  # [E, N] each
    k_al, k_co, k_se, k_cr, k_task = gains  # [E, 1] each

    speed = np.sqrt(vx * vx + vy * vy)  # [E, N]
    cruise = np.where(speed > 1e-9, k_cr * (V_CRUISE - speed) / np.maximum(speed, 1e-9), 0.0)
    arrive = V_CRUISE / np.maximum(np.sqrt(q[0] * q[0] + q[1] * q[1]), L_ARRIVE)  # [E, N]
    coh = k_co / L_COH  # [E, 1]
    ax = (k_al * mean[2] + coh * mean[0] + k_se * sep_x + cruise * vx
          + k_task * (arrive * q[0] - vx))  # [E, N]
    ay = (k_al * mean[3] + coh * mean[1] + k_se * sep_y + cruise * vy
          + k_task * (arrive * q[1] - vy))  # [E, N]
    scale = np.minimum(1.0, A_MAX / np.maximum(np.sqrt(ax * ax + ay * ay), 1e-9))  # [E, N]
    out = np.empty_like(state)  # [4, E, N]
    new_v = out[2:]  # [2, E, N]
    new_v[0] = vx + dt * (ax * scale + arena_containment_acceleration(px)) + impulse[0]
    new_v[1] = vy + dt * (ay * scale + arena_containment_acceleration(py)) + impulse[1]
    limit = np.minimum(1.0, V_MAX / np.maximum(np.sqrt(new_v[0] ** 2 + new_v[1] ** 2), 1e-9))
    new_v *= limit  # speed limit
    np.copyto(new_v, 0.0, where=~(act & act_next))  # dropped robots stop (+0.0, as np.where)
    np.multiply(new_v, dt * V_REF, out=out[:2])
    out[:2] += state[:2]
    inside = (out[:2] >= 0.0) & (out[:2] <= 1.0)  # [2, E, N]
    np.minimum(np.maximum(out[:2], 0.0, out=out[:2]), 1.0, out=out[:2])  # clip to the arena
    np.copyto(new_v, 0.0, where=~inside)  # a robot that hits a wall loses that velocity component
    return out


def _initial_layout(layout: str, n: int, task: str, cfg: PointMassConfig,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Initial positions and velocities [N, 2] of one episode."""
    # Flocking cruises along +x, so it starts in the left part of the arena.
    x_range = (0.15, 0.45) if task == "flocking" else (0.25, 0.75)
    centre = np.array([rng.uniform(*x_range), rng.uniform(0.25, 0.75)])  # [2]
    speed = rng.uniform(*cfg.initial_speed_range, size=n)  # [N]
    radius = np.clip(cfg.layout_spacing * np.sqrt(n) * 0.6, 0.05, 0.3)
    ang = rng.uniform(0.0, 2 * np.pi, size=n)  # [N]
    if layout == "flock":
        r = radius * np.sqrt(rng.uniform(size=n))  # [N]
        pos = centre + r[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
        heading = rng.uniform(0.0, 2 * np.pi) + rng.normal(0.0, 0.4, size=n)  # [N]
    elif layout == "mill":
        ring = min(max(radius * 1.5, 0.1), 0.3)  # outer radius of the annulus
        centre = np.clip(centre, ring + 0.05, 1.0 - ring - 0.05)  # keep the ring in the arena
        r = rng.uniform(0.6, 1.0, size=n) * ring  # [N]
        pos = centre + r[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
        heading = ang + rng.choice([-1.0, 1.0]) * np.pi / 2 + rng.normal(0.0, 0.2, size=n)
    elif layout == "split":
        axis_ang = rng.uniform(0.0, 2 * np.pi)
        axis = np.array([np.cos(axis_ang), np.sin(axis_ang)])  # [2]
        side = np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0)  # [N]
        r = 0.6 * radius * np.sqrt(rng.uniform(size=n))  # [N]
        pos = (centre + side[:, None] * (0.6 * radius + 0.03) * axis
               + r[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1))
        spread = rng.uniform(0.0, 0.8)
        heading = axis_ang + np.where(side > 0, 0.0, np.pi) + side * spread + rng.normal(0, 0.2, n)
    elif layout == "scatter":
        pos = rng.uniform(0.1, 0.9, size=(n, 2))
        heading = ang
    else:
        raise ValueError(f"unknown layout {layout!r}; known: {', '.join(LAYOUTS)}")
    vel = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # [N, 2]
    return np.clip(pos, 0.02, 0.98), vel


def _episode_gains(cfg: PointMassConfig, layout: str, rng: np.random.Generator) -> np.ndarray:
    """Law gains [4] of one episode: uniform in the ranges times the layout's scales, or exactly
    nominal with probability nominal_gain_prob."""
    ranges = np.array([cfg.alignment_range, cfg.cohesion_range, cfg.separation_range,
                       cfg.cruise_range])  # [4, 2]
    drawn = rng.uniform(ranges[:, 0], ranges[:, 1]) * np.array(LAYOUT_GAIN_SCALES[layout][:4])
    if rng.uniform() < cfg.nominal_gain_prob:
        return FlockingGains().as_array().astype(np.float64)
    return drawn


def _dropout_schedule(cfg: PointMassConfig, n: int, steps: int,
                      rng: np.random.Generator) -> np.ndarray:
    """Active flags [T, N] of one episode: some robots drop out at a random frame, may rejoin."""
    active = np.ones((steps, n), dtype=bool)
    max_drop = int(np.floor(cfg.dropout_max_fraction * n))
    if max_drop < 1 or rng.uniform() >= cfg.dropout_episode_prob:
        return active
    who = rng.choice(n, size=int(rng.integers(1, max_drop + 1)), replace=False)  # [D]
    start = rng.integers(steps // 20, max(steps - steps // 20, steps // 20 + 1), size=len(who))
    back = np.where(rng.uniform(size=len(who)) < cfg.rejoin_prob,
                    start + rng.integers(steps // 10, steps // 2 + 1, size=len(who)), steps)  # [D]
    frames = np.arange(steps)[:, None]  # [T, 1]
    active[:, who] = ~((frames >= start[None, :]) & (frames < back[None, :]))  # [T, D]
    return active


def _kick_schedule(cfg: PointMassConfig, n: int, steps: int,
                   rng: np.random.Generator) -> np.ndarray:
    """Velocity kicks [T, N, 2] of one episode: random subsets pushed together in one direction."""
    kicks = np.zeros((steps, n, 2))
    if rng.uniform() >= cfg.kick_episode_prob:
        return kicks
    for _ in range(int(rng.integers(1, cfg.kick_max_count + 1))):
        t = int(rng.integers(steps // 10, max(steps - steps // 10, steps // 10 + 1)))
        size = max(1, int(round(rng.uniform(*cfg.kick_fraction_range) * n)))
        who = rng.choice(n, size=size, replace=False)
        ang = rng.uniform(0.0, 2 * np.pi)
        kicks[t, who] += rng.uniform(*cfg.kick_speed_range) * np.array([np.cos(ang), np.sin(ang)])
    return kicks


def _draw_episode(cfg: PointMassConfig, task_spec, graph_kind, n: int,
                  rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Every random choice of one episode, drawn from ``rng`` alone (so an episode does not
    depend on the other episodes of its batch)."""
    steps = cfg.steps
    weights = np.asarray(cfg.layout_weights, dtype=np.float64)
    layout = LAYOUTS[int(rng.choice(len(LAYOUTS), p=weights / weights.sum()))]
    pos, vel = _initial_layout(layout, n, task_spec.name, cfg, rng)  # [N, 2] each
    return {
        "pos": pos, "vel": vel,
        "targets": task_spec.assign_targets(pos, rng),  # [N, 2]
        "static_adj": (graph_kind.build(n, rng) if not graph_kind.dynamic
                       else np.zeros((n, n), dtype=bool)),  # [N, N]
        "gains": _episode_gains(cfg, layout, rng),  # [4]
        "task_gain": np.asarray(rng.uniform(*task_spec.task_gain_range)
                                * LAYOUT_GAIN_SCALES[layout][4]),  # []
        "active": _dropout_schedule(cfg, n, steps, rng),  # [T, N]
        "impulse": _kick_schedule(cfg, n, steps, rng)
                   + rng.normal(0.0, cfg.process_noise, size=(steps, n, 2)),  # [T, N, 2]
    }


def simulate(cfg: PointMassConfig, *, task: str, n_robots: int, graph: str, n_episodes: int,
             rng: np.random.Generator) -> EpisodeBatch:
    """Simulate n_episodes episodes of n_robots robots; deterministic given ``rng``.

    task: a name in physics_server.tasks; graph: a name in physics_server.graphs. The episodes'
    random draws are taken from ``rng`` one episode after another, so this equals
    ``simulate_episodes(cfg, ..., rngs=[rng] * n_episodes)``.
    """
    if n_episodes < 1:
        raise ValueError(f"need n_episodes >= 1, got {n_episodes}")
    return simulate_episodes(cfg, task=task, n_robots=n_robots, graph=graph,
                             rngs=[rng] * n_episodes)


def simulate_episodes(cfg: PointMassConfig, *, task: str, n_robots: int, graph: str,
                      rngs: list[np.random.Generator]) -> EpisodeBatch:
    """Simulate one episode per Generator in ``rngs`` as one vectorised batch.

    Episode e uses only rngs[e] (drawn in order), so row e equals
    ``simulate(cfg, ..., n_episodes=1, rng=<a fresh copy of rngs[e]>)``: a writer that gives every
    episode its own seed can still simulate a whole group in one call.
    """
    task_spec = get_task(task)
    graph_kind = get_graph(graph)
    if n_robots < 2 or len(rngs) < 1:
        raise ValueError(f"need n_robots >= 2 and at least one episode, got {n_robots}, {len(rngs)}")
    if not graph_kind.dynamic and graph == "small_world" and n_robots < MAX_DEGREE + 1:
        raise ValueError(f"small_world needs n_robots >= {MAX_DEGREE + 1}, got {n_robots}")
    n_ep, n, steps = len(rngs), n_robots, cfg.steps

    # --- per-episode randomisation (a loop over episodes only, never over steps or robots) ---
    draws = [_draw_episode(cfg, task_spec, graph_kind, n, r) for r in rngs]
    stacked = {k: np.stack([d[k] for d in draws]) for k in draws[0]}
    pos, vel, targets = stacked["pos"], stacked["vel"], stacked["targets"]  # [E, N, 2]
    static_adj = stacked["static_adj"]  # [E, N, N]
    gains_arr = stacked["gains"]  # [E, 4]
    active = stacked["active"]  # [E, T, N]
    impulse = stacked["impulse"]  # [E, T, N, 2]

    vel = np.where(active[:, 0, :, None], vel, 0.0)
    state = np.ascontiguousarray(np.moveaxis(np.concatenate([pos, vel], axis=-1), -1, 0))  # [4, E, N]
    out_state = np.empty((n_ep, steps, n, 4), dtype=np.float32)  # frames, cast as stored
    out_task = np.empty((n_ep, steps, n, 2), dtype=np.float32)
    law_gains = np.concatenate([gains_arr, stacked["task_gain"][:, None]], axis=-1).T[:, :, None]  # [5, E, 1]
    offset = (np.arange(n_ep) * n)[:, None, None]  # [E, 1, 1] flat robot index of robot 0
    if graph_kind.dynamic:
        out_adj = np.empty((n_ep, steps, n, n), dtype=bool)
    else:  # fixed graph: slots once, masked by the active set per step, frames at the end
        static_idx, static_mask = neighbour_slots(static_adj, MAX_DEGREE)  # [E, N, K]
        nbr_flat = (static_idx + offset).reshape(n_ep * n, -1)  # [E*N, K]
        static_mask = static_mask.reshape(n_ep * n, -1)  # [E*N, K]
        out_adj = (static_adj[:, None] & active[..., :, None] & active[..., None, :])  # [E, T, N, N]
        nbr_op = neighbour_mean(nbr_flat, static_mask)
    constant_q = not task_spec.has_targets  # flocking: q is the same for every frame
    q = task_spec.task_vectors(pos, targets) if constant_q else None  # [E, N, 2]
    work = pair_workspace(n_ep, n)
    knn_k = min(KNN_K, n - 1)  # small swarms have fewer candidates
    for t in range(steps):
        act = active[:, t]  # [E, N]
        pairs = pair_geometry(state[0], state[1], act, work)  # dx, dy, d2 [E, N, N]
        if graph_kind.dynamic:  # mutual kNN from the same distances
            knn_idx = np.argpartition(pairs[2], knn_k - 1, axis=-1)[..., :knn_k]  # [E, N, k]
            knn_ok = np.take_along_axis(pairs[2], knn_idx, axis=-1) < _SENSED_D2  # [E, N, k]
            out_adj[:, t], nbr_mask = mutual_from_nearest(knn_idx, knn_ok, n)  # [E, N, N], [E, N, k]
            nbr_op = neighbour_mean((knn_idx + offset).reshape(n_ep * n, -1),
                                    nbr_mask.reshape(n_ep * n, -1))
        elif t == 0 or not np.array_equal(act, active[:, t - 1]):  # the active set changed
            act_flat = act.reshape(-1)  # [E*N]
            nbr_op = neighbour_mean(nbr_flat, static_mask & act_flat[nbr_flat] & act_flat[:, None])
        if not constant_q:
            q = task_spec.task_vectors(state[:2].transpose(1, 2, 0), targets)  # [E, N, 2]
        q_act = np.where(act[..., None], q, 0.0)  # [E, N, 2]
        out_state[:, t], out_task[:, t] = state.transpose(1, 2, 0), q_act
        state = fast_step(state, q_act.transpose(2, 0, 1), act, active[:, min(t + 1, steps - 1)],
                          nbr_op, law_gains, impulse[:, t].transpose(2, 0, 1), pairs, cfg.dt,
                          cfg.n_avoid)

    out_pos, out_vel = out_state[..., :2], out_state[..., 2:]  # [E, T, N, 2] views
    labels = collective_state(out_pos, out_vel, active, out_task, task)  # [E, T, 10]
    return EpisodeBatch(positions=np.ascontiguousarray(out_pos),
                        velocities=np.ascontiguousarray(out_vel), task_vectors=out_task,
                        active=active, adjacency=out_adj,
                        targets=targets.astype(np.float32), labels=labels,
                        gains=gains_arr.astype(np.float32))

