"""THE flocking law: alignment, cohesion, separation, cruise, plus a task term.

One function, ``flocking_acceleration``, serves both callers:

- the batched point-mass simulator (``physics_server.pointmass``) calls it with neighbour tensors
  of shape ``[E, N, K, 2]`` that it gathers from the communication graph;
- a robot process of the distributed runtime calls it with its own velocity and the locally
  sensed relative positions / velocities of its current neighbours, shape ``[K, 2]``.

Every array argument carries arbitrary leading axes ``...``; gains may be scalars or arrays that
broadcast to ``...`` (per-robot gains, e.g. a planner choosing cohesion/cruise per robot).

All quantities are in the normalised frame of ``physics_server.units``: relative positions in
arena units, velocities in normalised velocity units, the result in normalised velocity units
per second (the caller integrates ``v += DT * a``).

The law, for robot i with neighbour set N_i (mask), n_i = |N_i|, r_k = p_k - p_i, u_k = v_k - v_i:

    a_align = k_al * (1/n_i) sum_k u_k                                  (match neighbour velocity)
    a_coh   = k_co * (1/n_i) sum_k r_k / L_COH                           (move to neighbour centre)
    a_sep   = -k_se * sum_k w(|r_k|) r_k/|r_k|,  w(d) = clip(R_SEP/d - 1, 0, W_SEP_MAX)
    a_cru   = k_cr * (V_CRUISE - |v_i|) v_i/|v_i|                        (hold cruise speed)
    a_task  = k_task * (v_des - v_i),  v_des = V_CRUISE q / max(|q|, L_ARRIVE)
    a       = clip_norm(a_align + a_coh + a_sep + a_cru + a_task, A_MAX)

Separation may use a different set of robots (the ones physically sensed nearby) through
``avoid_rel_pos`` / ``avoid_mask``; without them it uses the neighbour set.
The task vector q is (1, 0) for flocking (v_des = cruise along +x) and the normalised
displacement to the assigned target for formation / coverage (arrive: v_des shrinks linearly
inside L_ARRIVE of the target).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarm_common.strict_keys import checked_fields

L_COH: float = 0.1
"""Cohesion length, arena units: a neighbour centre this far away gives |a_coh| = k_co."""
R_SEP: float = 0.06
"""Separation radius, arena units (0.6 m): neighbours closer than this push apart."""
W_SEP_MAX: float = 4.0
"""Cap of the separation kernel (reached at d = R_SEP / 5)."""
V_CRUISE: float = 1.0
"""Cruise speed, normalised velocity units (= V_REF)."""
L_ARRIVE: float = 0.1
"""Arrive radius, arena units: inside it the desired task speed falls linearly to zero."""
A_MAX: float = 4.0
"""Acceleration limit, normalised velocity units per second."""
WALL_MARGIN: float = 0.08
"""Width of the soft wall band, arena units."""
K_WALL: float = 3.0
"""Wall containment gain: acceleration at the wall itself."""

_EPS = 1e-9


@dataclass(frozen=True)
class FlockingGains:
    """Gains of the flocking law; each a float or an array broadcasting to the robots' axes.

    The nominal values are the paper's (alignment 0.9, cohesion 0.12, separation 1.8,
    cruise 0.55). ``task`` weights the task term; its default 0.3 is the nominal task gain.
    """

    alignment: float | np.ndarray = 0.9
    cohesion: float | np.ndarray = 0.12
    separation: float | np.ndarray = 1.8
    cruise: float | np.ndarray = 0.55
    task: float | np.ndarray = 0.3

    @classmethod
    def from_dict(cls, values: dict) -> "FlockingGains":
        """Build gains from a mapping; unknown keys are an error."""
        return cls(**checked_fields(cls, values, what="flocking gains"))

    def as_array(self) -> np.ndarray:
        """The four law gains (alignment, cohesion, separation, cruise) as float32 [..., 4]."""
        parts = np.broadcast_arrays(*(np.asarray(g, dtype=np.float64) for g in
                                      (self.alignment, self.cohesion, self.separation, self.cruise)))
        return np.stack(parts, axis=-1).astype(np.float32)


NOMINAL_GAINS = FlockingGains()


def _gain(g: float | np.ndarray) -> np.ndarray:
    """A gain broadcastable against a [..., 2] vector: append one trailing axis."""
    return np.asarray(g, dtype=np.float64)[..., None]


def _norm(vec: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """Euclidean norm over the last axis of 2-vectors (cheaper than np.linalg.norm here)."""
    out = np.sqrt(vec[..., 0] ** 2 + vec[..., 1] ** 2)
    return out[..., None] if keepdims else out


def _clip_norm(vec: np.ndarray, limit: float) -> np.ndarray:
    """Scale vectors [..., 2] whose norm exceeds ``limit`` back onto the limit."""
    return vec * np.minimum(1.0, limit / np.maximum(_norm(vec, keepdims=True), _EPS))


def separation_term(rel_pos: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Unit-gain separation push sum_k -w(|r_k|) r_k/|r_k| over masked robots -> [..., 2]."""
    dist = np.maximum(_norm(rel_pos), _EPS)  # [..., K]
    weight = np.clip(R_SEP / dist - 1.0, 0.0, W_SEP_MAX) * mask / dist  # [..., K]
    return -np.einsum("...k,...kd->...d", weight, rel_pos)  # [..., 2]


def flocking_acceleration(rel_pos: np.ndarray, rel_vel: np.ndarray, nbr_mask: np.ndarray,
                          vel: np.ndarray, task_vec: np.ndarray,
                          gains: FlockingGains = NOMINAL_GAINS, *,
                          avoid_rel_pos: np.ndarray | None = None,
                          avoid_mask: np.ndarray | None = None) -> np.ndarray:
    """Acceleration [..., 2] of the flocking law (see module docstring for the equations).

    rel_pos, rel_vel: [..., K, 2] neighbour position / velocity minus the robot's own.
    nbr_mask: [..., K] bool, which of the K slots hold a real neighbour.
    vel, task_vec: [..., 2] own velocity and task vector.
    gains: FlockingGains with scalars or arrays broadcasting to ``...``.
    avoid_rel_pos, avoid_mask: optional [..., M, 2] / [..., M] robots used for separation only
    (physically sensed nearby robots); default: the neighbour set.
    A robot without neighbours gets only the cruise and task terms.
    """
    rel_pos = np.asarray(rel_pos, dtype=np.float64)
    rel_vel = np.asarray(rel_vel, dtype=np.float64)
    vel = np.asarray(vel, dtype=np.float64)
    task_vec = np.asarray(task_vec, dtype=np.float64)
    mask = np.asarray(nbr_mask, dtype=np.float64)  # [..., K]
    count = mask.sum(axis=-1, keepdims=True)  # [..., 1]
    inv_count = 1.0 / np.maximum(count, 1.0)  # [..., 1]; zero neighbours -> sums are zero

    mean_rel_vel = np.einsum("...k,...kd->...d", mask, rel_vel) * inv_count  # [..., 2]
    mean_rel_pos = np.einsum("...k,...kd->...d", mask, rel_pos) * inv_count  # [..., 2]
    if avoid_rel_pos is None:
        sep = separation_term(rel_pos, mask)  # [..., 2]
    else:
        if avoid_mask is None:
            raise ValueError("avoid_rel_pos given without avoid_mask")
        sep = separation_term(np.asarray(avoid_rel_pos, dtype=np.float64),
                              np.asarray(avoid_mask, dtype=np.float64))

    speed = _norm(vel, keepdims=True)  # [..., 1]
    heading = np.where(speed > _EPS, vel / np.maximum(speed, _EPS), 0.0)  # [..., 2]
    q_norm = _norm(task_vec, keepdims=True)  # [..., 1]
    v_des = V_CRUISE * task_vec / np.maximum(q_norm, L_ARRIVE)  # [..., 2]

    acc = (_gain(gains.alignment) * mean_rel_vel
           + _gain(gains.cohesion) * mean_rel_pos / L_COH
           + _gain(gains.separation) * sep
           + _gain(gains.cruise) * (V_CRUISE - speed) * heading
           + _gain(gains.task) * (v_des - vel))  # [..., 2]
    return _clip_norm(acc, A_MAX)


def arena_containment_acceleration(pos: np.ndarray) -> np.ndarray:
    """Soft-wall acceleration [..., 2] pushing a robot at pos [..., 2] back into [0, 1]^2.

    Zero farther than WALL_MARGIN from every wall; grows linearly to K_WALL at a wall. This is
    the world's term, added by the simulator (and usable by a robot that knows its position).
    """
    pos = np.asarray(pos, dtype=np.float64)
    low = np.maximum(WALL_MARGIN - pos, 0.0)  # [..., 2] depth into the low band
    high = np.maximum(pos - (1.0 - WALL_MARGIN), 0.0)  # [..., 2] depth into the high band
    return K_WALL * (low - high) / WALL_MARGIN
