"""The ten collective quantities, their fixed scales, the utility u, and a regime summary.

All quantities are computed over the ACTIVE robots only (A = active set, n = |A|); with n = 0
every quantity is 0. Positions p are normalised arena units, velocities v normalised units.
Notation: c = mean_A p (centroid), r_i = p_i - c, x^ = x/|x| (0 for |x| < 1e-9),
d_i = distance from i to its nearest other active robot (inf if none).

| quantity | definition | range |
|---|---|---|
| polarization | |mean_A v^_i| | [0,1] |
| target_alignment | (1 + mean_A v^_i . q^_i) / 2 | [0,1] |
| cohesion | mean_A clip(1 - d_i / R_PROX, 0, 1) | [0,1] |
| dispersion | sqrt(mean_A |r_i|^2) (radius of gyration, arena units) | [0, 0.71] |
| angular_momentum | |mean_A r^_i x v^_i| (milling order parameter) | [0,1] |
| connectivity | largest component / n, proximity graph |p_i - p_j| < R_PROX | (0,1] |
| cluster_count | (#components - 1) / (n - 1) of that graph (0 for n <= 1) | [0,1] |
| collision_fraction | fraction of A with d_i < R_COLLIDE | [0,1] |
| mean_speed | mean_A |v_i| / V_MAX | [0,1] |
| task_score | task's score (see physics_server.tasks) | [0,1] |

R_PROX = 0.15 arena units (1.5 m), R_COLLIDE = 0.02 arena units (0.2 m).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from physics_server.tasks import get_task
from physics_server.tasks.flocking import HEADING
from physics_server.tasks.formation import target_score
from physics_server.units import V_MAX

QUANTITY_NAMES: tuple[str, ...] = (
    "polarization", "target_alignment", "cohesion", "dispersion", "angular_momentum",
    "connectivity", "cluster_count", "collision_fraction", "mean_speed", "task_score",
)
QUANTITY_INDEX: dict[str, int] = {name: i for i, name in enumerate(QUANTITY_NAMES)}

QUANTITY_SCALES: np.ndarray = np.array(
    [1.0,   # polarization: full range
     1.0,   # target_alignment: full range
     1.0,   # cohesion: full range
     0.25,  # dispersion: a swarm spread over half the arena has radius of gyration ~0.25
     1.0,   # angular_momentum: full range
     1.0,   # connectivity: full range
     0.25,  # cluster_count: e.g. 4 components out of 13 robots
     0.1,   # collision_fraction: one robot in ten in contact
     0.5,   # mean_speed: the cruise speed V_CRUISE / V_MAX
     1.0],  # task_score: full range
    dtype=np.float64)
"""Fixed physical scale s of each quantity; E_acc = mean(((yhat - y) / s)^2)."""

R_PROX: float = 0.15
"""Proximity radius (arena units, 1.5 m) of the graph behind connectivity / cluster count / cohesion."""
R_COLLIDE: float = 0.02
"""Collision radius (arena units, 0.2 m): two robots closer than this are in contact."""

_EPS = 1e-9
_MAX_PAIRS_PER_CHUNK = 2**18  # frames are processed in chunks of about this many pairs
# Why small chunks + reused buffers: [F, N] temporaries stay below malloc's mmap threshold and
# the [F, N, N] ones are preallocated; fresh large arrays are page-faulted on every use, which
# cost more than the arithmetic.


def _unit(vec: np.ndarray) -> np.ndarray:
    """x / |x| on the last axis (2-vectors), 0 where |x| < eps."""
    norm = np.sqrt(vec[..., 0] ** 2 + vec[..., 1] ** 2)[..., None]  # [..., 1] as np.linalg.norm
    return np.where(norm > _EPS, vec / np.maximum(norm, _EPS), 0.0)


def _below_sqrt_threshold(radius: float) -> float:
    """Smallest float c with sqrt(c) >= radius, so ``d2 < c`` decides ``sqrt(d2) < radius``
    exactly (sqrt is monotone and correctly rounded) without taking N^2 square roots."""
    c = radius * radius
    while np.sqrt(c) >= radius:
        c = np.nextafter(c, 0.0)
    while np.sqrt(c) < radius:
        c = np.nextafter(c, np.inf)
    return float(c)


_PROX_D2 = _below_sqrt_threshold(R_PROX)
_FAR = 1.0e3  # inactive robots are parked this far apart: never near, never nearest


def _components(close: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Largest component size and component count per frame over active robots.

    close: [F, N, N] bool proximity edges (only between active robots; one direction suffices,
    e.g. the upper triangle: scipy treats them as undirected); active: [F, N]. One block-diagonal
    sparse graph holds all frames, built directly in CSR form, so scipy labels them in one call.
    """
    n_frames, n = active.shape
    size = n_frames * n
    upper = np.flatnonzero(close)  # flat (f, i, j) of the edges
    row = upper // n  # [P] node f * N + i (sorted, as flatnonzero is)
    col = row - row % n + upper % n  # [P] node f * N + j
    indptr = np.zeros(size + 1, dtype=np.int64)
    np.cumsum(np.bincount(row, minlength=size), out=indptr[1:])
    graph = csr_matrix((np.ones(len(col), dtype=np.int8), col, indptr), shape=(size, size))
    n_comp, labels = connected_components(graph, directed=False)
    active_flat = active.reshape(-1).astype(np.float64)  # [F*N]
    comp_size = np.bincount(labels, weights=active_flat, minlength=n_comp)  # [C]
    comp_frame = np.zeros(n_comp, dtype=np.int64)
    comp_frame[labels] = np.arange(size) // n
    largest = np.zeros(n_frames)
    if np.all(np.diff(comp_frame) >= 0):  # scipy numbers components by first node: frame order
        starts = np.flatnonzero(np.r_[True, np.diff(comp_frame) > 0])  # [F] first component
        largest[comp_frame[starts]] = np.maximum.reduceat(comp_size, starts)
    else:
        np.maximum.at(largest, comp_frame, comp_size)
    count = np.bincount(comp_frame[comp_size > 0], minlength=n_frames).astype(np.float64)
    return largest, count


def _task_scores(vel: np.ndarray, task_vec: np.ndarray, weight: np.ndarray,
                 task: str | None) -> np.ndarray:
    """task_score per frame [F]; task None -> flocking where every active q is (1, 0)."""
    if task is not None:
        return get_task(task).score(vel, task_vec, weight)
    is_heading = np.all(np.abs(task_vec - HEADING) < 1e-6, axis=-1) | (weight == 0)  # [F, N]
    flock = np.all(is_heading, axis=-1)  # [F]
    flock_score = get_task("flocking").score(vel, task_vec, weight)
    return np.where(flock, flock_score, target_score(task_vec, weight))


def _frames(pos: np.ndarray, vel: np.ndarray, active: np.ndarray, task_vec: np.ndarray,
            task: str | None, work: tuple[np.ndarray, ...]) -> np.ndarray:
    """Collective state of F frames: pos/vel/task_vec [F, N, 2], active [F, N] -> [F, 10].

    work: (float, float, bool, bool) buffers of at least [F, N, N] reused across chunks.
    """
    n_frames, n = active.shape
    d2, dy, close, upper = (buf[:n_frames] for buf in work)
    w = active.astype(np.float64)  # [F, N]
    count = w.sum(axis=-1)  # [F]
    inv = 1.0 / np.maximum(count, 1.0)  # [F]
    heading = _unit(vel)  # [F, N, 2]
    out = np.zeros((n_frames, len(QUANTITY_NAMES)))

    out[:, 0] = np.linalg.norm(np.einsum("fn,fnd->fd", w, heading), axis=-1) * inv
    cos_task = (heading * _unit(task_vec)).sum(axis=-1)  # [F, N]
    out[:, 1] = 0.5 * (1.0 + (cos_task * w).sum(axis=-1) * inv)

    centroid = np.einsum("fn,fnd->fd", w, pos) * inv[:, None]  # [F, 2]
    rel = pos - centroid[:, None, :]  # [F, N, 2]
    out[:, 3] = np.sqrt((np.einsum("fnd,fnd->fn", rel, rel) * w).sum(axis=-1) * inv)
    rel_unit = _unit(rel)  # [F, N, 2]
    cross = rel_unit[..., 0] * heading[..., 1] - rel_unit[..., 1] * heading[..., 0]  # [F, N]
    out[:, 4] = np.abs((cross * w).sum(axis=-1)) * inv

    # Pair distances: inactive robots are parked far apart (never within R_PROX of anything,
    # never anyone's nearest), the diagonal is inf; squared distances only (no N^2 sqrt).
    park = _FAR * (1.0 + np.arange(n, dtype=np.float64))  # [N] distinct far x positions
    px = np.where(active, pos[..., 0], park)  # [F, N]
    py = np.where(active, pos[..., 1], 0.0)  # [F, N]
    np.subtract(px[:, None, :], px[:, :, None], out=d2)  # [F, N, N]
    d2 *= d2
    np.subtract(py[:, None, :], py[:, :, None], out=dy)  # [F, N, N]
    dy *= dy
    d2 += dy
    d2.reshape(n_frames, n * n)[:, ::n + 1] = np.inf  # no self pairs
    nearest = np.sqrt(d2.min(axis=1))  # [F, N]; d2 is symmetric, and the middle axis reduces faster
    nearest = np.where(count[:, None] > 1, nearest, np.inf)  # alone: nobody is nearest
    out[:, 2] = (np.clip(1.0 - nearest / R_PROX, 0.0, 1.0) * w).sum(axis=-1) * inv
    np.less(d2, _PROX_D2, out=close)  # [F, N, N] proximity graph
    np.logical_and(close, np.triu(np.ones((n, n), dtype=bool), 1), out=upper)  # edges i < j
    largest, n_comp = _components(upper, active)
    out[:, 5] = largest * inv
    out[:, 6] = np.where(count > 1, (n_comp - 1.0) / np.maximum(count - 1.0, 1.0), 0.0)
    out[:, 7] = ((nearest < R_COLLIDE) * w).sum(axis=-1) * inv
    out[:, 8] = (np.linalg.norm(vel, axis=-1) * w).sum(axis=-1) * inv / V_MAX
    out[:, 9] = _task_scores(vel, task_vec, w, task)
    out[count == 0] = 0.0
    return out


def collective_state(positions: np.ndarray, velocities: np.ndarray, active: np.ndarray,
                     task_vectors: np.ndarray, task: str | None = None) -> np.ndarray:
    """The ten collective quantities (order QUANTITY_NAMES) -> [..., 10] float32.

    positions, velocities, task_vectors: [..., N, 2]; active: [..., N] bool. Leading axes are
    frames (one frame or e.g. [E, T]). Inactive robots are ignored entirely. ``task`` picks the
    task score (see physics_server.tasks); None infers per frame: flocking when every active
    task vector is (1, 0), the target-distance score otherwise. Definitions: module docstring.
    """
    # Converted to float64 chunk by chunk below (no full-size float64 copies of the inputs).
    pos, vel, q = (np.asarray(a) for a in (positions, velocities, task_vectors))
    act = np.asarray(active, dtype=bool)
    lead, n = act.shape[:-1], act.shape[-1]
    if pos.shape != lead + (n, 2) or vel.shape != pos.shape or q.shape != pos.shape:
        raise ValueError(f"shape mismatch: positions {pos.shape}, velocities {vel.shape}, "
                         f"task_vectors {q.shape}, active {act.shape}")
    n_frames = int(np.prod(lead))
    pos, vel, q, act = (a.reshape((n_frames,) + a.shape[len(lead):]) for a in (pos, vel, q, act))
    chunk = min(max(1, _MAX_PAIRS_PER_CHUNK // max(n * n, 1)), max(n_frames, 1))
    work = (np.empty((chunk, n, n)), np.empty((chunk, n, n)), np.empty((chunk, n, n), dtype=bool),
            np.empty((chunk, n, n), dtype=bool))
    out = np.empty((n_frames, len(QUANTITY_NAMES)), dtype=np.float32)
    for start in range(0, n_frames, chunk):
        sl = slice(start, start + chunk)
        out[sl] = _frames(pos[sl].astype(np.float64), vel[sl].astype(np.float64), act[sl],
                          q[sl].astype(np.float64), task, work)
    return out.reshape(lead + (len(QUANTITY_NAMES),))


def utility(q: np.ndarray) -> np.ndarray:
    """u = task_score - 0.5 (1 - connectivity) - 2 collision_fraction, q [..., 10] -> [...]."""
    q = np.asarray(q)
    return (q[..., QUANTITY_INDEX["task_score"]]
            - 0.5 * (1.0 - q[..., QUANTITY_INDEX["connectivity"]])
            - 2.0 * q[..., QUANTITY_INDEX["collision_fraction"]])


REGIME_WINDOW: int = 50
"""Frames at the end of an episode that decide its regime."""


def episode_regimes(labels: np.ndarray) -> dict[str, np.ndarray]:
    """Per-episode regime flags from labels [E, T, 10] (not mutually exclusive).

    Over the last REGIME_WINDOW frames (means): ``flocking``: polarization > 0.8 and
    connectivity > 0.9; ``milling``: angular_momentum > 0.5 and polarization < 0.5;
    ``fragmented``: connectivity < 0.9 (two or more proximity components);
    ``losing_connectivity``: connectivity fell by > 0.2 from the first REGIME_WINDOW frames.
    """
    lab = np.asarray(labels, dtype=np.float64)
    tail = lab[:, -REGIME_WINDOW:].mean(axis=1)  # [E, 10]
    head = lab[:, :REGIME_WINDOW].mean(axis=1)  # [E, 10]
    pol, ang, con = (QUANTITY_INDEX[k] for k in ("polarization", "angular_momentum", "connectivity"))
    return {
        "flocking": (tail[:, pol] > 0.8) & (tail[:, con] > 0.9),
        "milling": (tail[:, ang] > 0.5) & (tail[:, pol] < 0.5),
        "fragmented": tail[:, con] < 0.9,
        "losing_connectivity": head[:, con] - tail[:, con] > 0.2,
    }


def regime_spread(labels: np.ndarray, quantiles=(0.05, 0.25, 0.5, 0.75, 0.95)) -> dict:
    """Spread of every quantity over all frames plus the fraction of episodes in each regime.

    labels: [E, T, 10]. Returns {"quantiles": {name: [q...]}, "std": {name: s},
    "regime_fraction": {regime: f}, "episodes": E}.
    """
    lab = np.asarray(labels, dtype=np.float64)
    flat = lab.reshape(-1, lab.shape[-1])  # [E*T, 10]
    qs = np.quantile(flat, quantiles, axis=0)  # [Q, 10]
    regimes = episode_regimes(lab)
    return {
        "quantiles": {name: [round(float(v), 4) for v in qs[:, k]] for k, name in enumerate(QUANTITY_NAMES)},
        "std": {name: round(float(flat[:, k].std()), 4) for k, name in enumerate(QUANTITY_NAMES)},
        "regime_fraction": {k: round(float(v.mean()), 4) for k, v in regimes.items()},
        "episodes": int(lab.shape[0]),
    }


def format_regime_spread(spread: dict) -> str:
    """Human-readable table of ``regime_spread`` output."""
    lines = [f"{'quantity':<20} {'p05':>7} {'p25':>7} {'p50':>7} {'p75':>7} {'p95':>7} {'std':>7}"]
    for name, qs in spread["quantiles"].items():
        lines.append(f"{name:<20} " + " ".join(f"{v:7.3f}" for v in qs) + f" {spread['std'][name]:7.3f}")
    lines.append("regime fraction of episodes: " + ", ".join(
        f"{k} {v:.2f}" for k, v in spread["regime_fraction"].items()) + f" (E = {spread['episodes']})")
    return "\n".join(lines)
