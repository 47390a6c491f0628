"""Communication graphs: a registry of ``small_world``, ``ring`` and ``mutual_knn``.

- ``small_world``: a 4-regular ring lattice (each robot linked to its 2 nearest indices on each
  side) rewired by connectivity-preserving double-edge swaps (networkx
  ``connected_double_edge_swap``), so every degree stays exactly 4 and the graph stays
  connected. Fixed per episode (built from the episode's Generator).
- ``ring``: robot i linked to i-1 and i+1 (mod N); degree 2; fixed.
- ``mutual_knn``: i~j when j is among i's k = 4 nearest active robots AND i among j's;
  recomputed every step from positions; degree <= 4.

Every graph is restricted to active robots: an inactive robot has no edges (``restrict_to_active``).
Adjacencies are bool ``[..., N, N]``, symmetric, with an empty diagonal.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import networkx as nx
import numpy as np

MAX_DEGREE: int = 4
"""Degree bound shared by all graphs (neighbour tensors use K = MAX_DEGREE slots)."""
KNN_K: int = 4
"""k of the mutual-kNN graph."""
SMALL_WORLD_SWAP_FRACTION: float = 0.5
"""Double-edge swaps attempted per edge of the ring lattice when building a small world."""


def ring_lattice(n: int, half_degree: int) -> np.ndarray:
    """Ring lattice [N, N] bool: i linked to i±1..i±half_degree (mod N)."""
    if n < 2 * half_degree + 1:
        raise ValueError(f"a ring lattice of half degree {half_degree} needs N >= "
                         f"{2 * half_degree + 1}, got {n}")
    idx = np.arange(n)
    offset = (idx[None, :] - idx[:, None]) % n  # [N, N]
    ring_dist = np.minimum(offset, n - offset)  # [N, N]
    return (ring_dist >= 1) & (ring_dist <= half_degree)


def ring_adjacency(n: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """Ring graph [N, N] bool (degree 2). ``rng`` is unused (the ring is deterministic)."""
    return ring_lattice(n, 1)


def small_world_adjacency(n: int, rng: np.random.Generator) -> np.ndarray:
    """Connected bounded small world [N, N] bool, every degree exactly MAX_DEGREE.

    Starts from the 4-regular ring lattice and applies connectivity-preserving double-edge swaps
    (degree preserving), seeded from ``rng``.
    """
    lattice = ring_lattice(n, MAX_DEGREE // 2)  # [N, N]
    # Built directly (nodes 0..N-1, edges in row-major order, as nx.from_numpy_array would):
    # the converters cost more than the swaps themselves.
    graph = nx.Graph()
    graph.add_nodes_from(range(n))
    graph.add_edges_from(zip(*np.nonzero(lattice)))
    n_swaps = max(1, int(SMALL_WORLD_SWAP_FRACTION * graph.number_of_edges()))
    seed = int(rng.integers(0, 2**31 - 1))
    if n > MAX_DEGREE + 1:  # the complete graph K5 admits no swap
        nx.connected_double_edge_swap(graph, nswap=n_swaps, seed=seed)
    adjacency = np.zeros((n, n), dtype=bool)
    edges = np.array(graph.edges(), dtype=np.int64).reshape(-1, 2)  # [|E|, 2]
    adjacency[edges[:, 0], edges[:, 1]] = adjacency[edges[:, 1], edges[:, 0]] = True
    return adjacency


def mutual_knn_adjacency(pos: np.ndarray, active: np.ndarray, k: int = KNN_K) -> np.ndarray:
    """Mutual k-nearest-neighbour graph [..., N, N] bool over active robots.

    pos: [..., N, 2]; active: [..., N] bool. Inactive robots are neither neighbours nor have any.
    """
    pos = np.asarray(pos, dtype=np.float64)
    active = np.asarray(active, dtype=bool)
    n = pos.shape[-2]
    diff = pos[..., None, :, :] - pos[..., :, None, :]  # [..., N, N, 2]
    dist2 = np.einsum("...d,...d->...", diff, diff)  # [..., N, N]
    valid = active[..., :, None] & active[..., None, :] & ~np.eye(n, dtype=bool)  # [..., N, N]
    dist2 = np.where(valid, dist2, np.inf)
    kk = min(k, n - 1)
    nearest = np.argpartition(dist2, kk - 1, axis=-1)[..., :kk]  # [..., N, kk]
    chosen = np.take_along_axis(dist2, nearest, axis=-1) < np.inf  # [..., N, kk]
    return mutual_from_nearest(nearest, chosen, n)[0]


def mutual_from_nearest(nearest: np.ndarray, chosen: np.ndarray,
                        n: int) -> tuple[np.ndarray, np.ndarray]:
    """Mutual-kNN graph from each robot's k nearest robots.

    nearest: [..., N, k] indices, chosen: [..., N, k] bool (real robots). Returns the adjacency
    [..., N, N] bool and, per slot, whether that nearest robot is a mutual neighbour [..., N, k].
    """
    knn = np.zeros(nearest.shape[:-1] + (n,), dtype=bool)  # [..., N, N]
    np.put_along_axis(knn, nearest, chosen, axis=-1)
    adjacency = knn & np.swapaxes(knn, -1, -2)
    return adjacency, np.take_along_axis(adjacency, nearest, axis=-1) & chosen


def restrict_to_active(adjacency: np.ndarray, active: np.ndarray) -> np.ndarray:
    """Drop every edge touching an inactive robot: adjacency [..., N, N], active [..., N]."""
    active = np.asarray(active, dtype=bool)
    return adjacency & active[..., :, None] & active[..., None, :]


def neighbour_slots(adjacency: np.ndarray, k: int = MAX_DEGREE) -> tuple[np.ndarray, np.ndarray]:
    """Neighbour index tensor for the flocking law.

    adjacency: [..., N, N] bool with row degree <= k. Returns (idx [..., N, k] int, mask
    [..., N, k] bool): the first k neighbours of each robot in index order; unused slots have
    mask False (and idx pointing at the robot itself).
    """
    adjacency = np.asarray(adjacency, dtype=bool)
    n = adjacency.shape[-1]
    if adjacency.sum(axis=-1).max(initial=0) > k:
        raise ValueError(f"adjacency has a degree above the {k} neighbour slots")
    # Stable sort puts neighbours (key 0) first, in index order.
    order = np.argsort(~adjacency, axis=-1, kind="stable")[..., :k]  # [..., N, k]
    mask = np.take_along_axis(adjacency, order, axis=-1)  # [..., N, k]
    own = np.broadcast_to(np.arange(n)[:, None], order.shape)  # [..., N, k]
    return np.where(mask, order, own), mask


@dataclass(frozen=True)
class GraphKind:
    """A registered communication graph.

    ``dynamic`` graphs are recomputed every step from positions (``from_positions``);
    static graphs are built once per episode (``build``) and then restricted to the active set.
    """

    name: str
    dynamic: bool
    build: Callable[[int, np.random.Generator], np.ndarray] | None = None
    from_positions: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
    min_robots: int = 2
    """The fewest robots the graph can be built for (a ring lattice of half degree h needs 2 h + 1)."""


GRAPHS: dict[str, GraphKind] = {
    "small_world": GraphKind("small_world", dynamic=False, build=small_world_adjacency,
                             min_robots=MAX_DEGREE + 1),
    "ring": GraphKind("ring", dynamic=False, build=ring_adjacency, min_robots=3),
    "mutual_knn": GraphKind("mutual_knn", dynamic=True, from_positions=mutual_knn_adjacency),
}


def get_graph(name: str) -> GraphKind:
    """Look up a graph kind by name; unknown name -> ValueError listing the known names."""
    try:
        return GRAPHS[name]
    except KeyError:
        raise ValueError(f"unknown graph {name!r}; known graphs: {', '.join(sorted(GRAPHS))}") from None


def graph_adjacency(name: str, pos: np.ndarray, active: np.ndarray,
                    rng: np.random.Generator) -> np.ndarray:
    """One frame of graph ``name`` [N, N] bool over the active robots (pos [N, 2], active [N])."""
    kind = get_graph(name)
    if kind.dynamic:
        return kind.from_positions(pos, active)
    return restrict_to_active(kind.build(len(active), rng), active)
