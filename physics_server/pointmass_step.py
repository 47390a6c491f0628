"""One model step of the batched point-mass swarm [E episodes, N robots], in two formulations.

- The slot formulation (the reference): ``swarm_acceleration`` (from ``pair_distances2``,
  ``nearest_slots``, ``slot_acceleration``) then ``integrate``.
- The fast path the simulator runs: ``pair_geometry`` (+ ``pair_workspace`` buffers),
  ``separation_pairs``, ``neighbour_mean``, ``pack_gains`` and ``fast_step``; ``advance`` wraps it
  with the reference's signature and equals ``integrate(swarm_acceleration(...))`` to float
  rounding (tests/test_pointmass_speed_equivalence.py). See docs/world.md.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix

from physics_server.flocking import (A_MAX, L_ARRIVE, L_COH, R_SEP, V_CRUISE, W_SEP_MAX,
                                     FlockingGains, arena_containment_acceleration,
                                     flocking_acceleration)
from physics_server.graphs import MAX_DEGREE, neighbour_slots
from physics_server.units import V_MAX, V_REF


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
              dt: float, v_ref: float = V_REF) -> tuple[np.ndarray, np.ndarray]:
    """Apply the law acceleration acc [E, N, 2] plus walls, impulse, limits: (pos', vel').

    impulse [E, N, 2] is added to the velocity (kicks + process noise). Robots inactive now or
    at the next frame stop (v' = 0); positions are clipped to the arena and the velocity of a
    robot that hit a wall is zeroed.
    """
    vel = vel + dt * (acc + arena_containment_acceleration(pos)) + impulse  # [E, N, 2]
    speed = np.sqrt((vel ** 2).sum(axis=-1, keepdims=True))  # [E, N, 1]
    vel = vel * np.minimum(1.0, V_MAX / np.maximum(speed, 1e-9))
    vel = np.where((active & active_next)[..., None], vel, 0.0)  # dropped robots stop
    pos = pos + dt * v_ref * vel
    outside = (pos < 0.0) | (pos > 1.0)  # [E, N, 2]
    return np.clip(pos, 0.0, 1.0), np.where(outside, 0.0, vel)


def advance(pos: np.ndarray, vel: np.ndarray, task_vec: np.ndarray, active: np.ndarray,
            active_next: np.ndarray, adjacency: np.ndarray, gains: FlockingGains,
            impulse: np.ndarray, dt: float, n_avoid: int,
            v_ref: float = V_REF) -> tuple[np.ndarray, np.ndarray]:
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
                    np.moveaxis(impulse, -1, 0), pairs, dt, n_avoid, v_ref)  # [4, E, N]
    return np.moveaxis(out[:2], 0, -1), np.moveaxis(out[2:], 0, -1)


def pack_gains(gains: FlockingGains) -> np.ndarray:
    """The five law gains (alignment, cohesion, separation, cruise, task) stacked on a first axis
    [5, ...], each gain broadcast to the others' shape (e.g. [E, 1] -> [5, E, 1])."""
    return np.stack(np.broadcast_arrays(*(np.asarray(g, dtype=np.float64) for g in
                                          (gains.alignment, gains.cohesion, gains.separation,
                                           gains.cruise, gains.task))))


_FAR = 1.0e3   # inactive robots are parked this far apart: never close, never anyone's nearest
SENSED_D2 = 100.0  # squared distances below this are between two active robots (arena is 1x1)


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
              dt: float, n_avoid: int, v_ref: float = V_REF) -> np.ndarray:
    """One model step of every robot (law + walls + integration) on x / y planes: -> state'.

    state: [4, E, N] planes (x, y, vx, vy); q: [2, E, N] task vectors; act, act_next: [E, N];
    nbr_op: ``neighbour_mean`` (operator, row sums) of the step's graph; gains: ``pack_gains`` [5, E, 1] (or
    [5, E, N]); impulse: [2, E, N]; pairs: ``pair_geometry`` of the state. Same dynamics as
    ``integrate(swarm_acceleration(...))`` to float rounding; v_ref: arena units per second of one
    velocity unit (the world's speed scale). Why planes: ~50 numpy calls per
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
    np.multiply(new_v, dt * v_ref, out=out[:2])
    out[:2] += state[:2]
    inside = (out[:2] >= 0.0) & (out[:2] <= 1.0)  # [2, E, N]
    np.minimum(np.maximum(out[:2], 0.0, out=out[:2]), 1.0, out=out[:2])  # clip to the arena
    np.copyto(new_v, 0.0, where=~inside)  # a robot that hits a wall loses that velocity component
    return out
