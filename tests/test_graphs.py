"""Communication graphs: degree bounds, symmetry, connectivity, the registry."""

import networkx as nx
import numpy as np
import pytest

from physics_server.graphs import (GRAPHS, MAX_DEGREE, get_graph, graph_adjacency,
                                   mutual_knn_adjacency, neighbour_slots, restrict_to_active,
                                   ring_adjacency, small_world_adjacency)

SIZES = [10, 18, 36, 72, 108]


def _check_simple(adj):
    assert adj.dtype == bool
    assert np.array_equal(adj, np.swapaxes(adj, -1, -2))
    assert not np.any(np.diagonal(adj, axis1=-2, axis2=-1))


@pytest.mark.parametrize("n", SIZES)
def test_degree_bound_all_graphs(n):
    rng = np.random.default_rng(n)
    pos = rng.uniform(size=(n, 2))
    active = np.ones(n, dtype=bool)
    for name in GRAPHS:
        adj = graph_adjacency(name, pos, active, rng)
        _check_simple(adj)
        assert adj.sum(axis=1).max() <= MAX_DEGREE, name


@pytest.mark.parametrize("n", SIZES)
def test_small_world_connected_regular_and_rewired(n):
    adj = small_world_adjacency(n, np.random.default_rng(7))
    _check_simple(adj)
    assert np.all(adj.sum(axis=1) == 4)
    assert nx.is_connected(nx.from_numpy_array(adj.astype(int)))
    # Rewired: not the plain ring lattice (long-range links exist).
    lattice = ring_adjacency(n) | (np.roll(np.eye(n, dtype=bool), 2, 1) | np.roll(np.eye(n, dtype=bool), -2, 1))
    assert not np.array_equal(adj, lattice)
    assert np.array_equal(adj, small_world_adjacency(n, np.random.default_rng(7)))


@pytest.mark.parametrize("n", SIZES)
def test_ring_degree_two(n):
    adj = ring_adjacency(n)
    _check_simple(adj)
    assert np.all(adj.sum(axis=1) == 2)
    assert nx.is_connected(nx.from_numpy_array(adj.astype(int)))


def test_mutual_knn_symmetric_and_mutual():
    rng = np.random.default_rng(1)
    pos = rng.uniform(size=(5, 30, 2))
    active = rng.uniform(size=(5, 30)) > 0.2
    adj = mutual_knn_adjacency(pos, active)
    _check_simple(adj)
    assert not np.any(adj & ~(active[:, :, None] & active[:, None, :]))
    # Each edge i~j: j within i's 4 nearest active robots (brute force check).
    for e in range(5):
        act = np.flatnonzero(active[e])
        d = np.linalg.norm(pos[e][act][:, None] - pos[e][act][None], axis=-1) + np.eye(len(act)) * 9
        knn = np.zeros((len(act), len(act)), dtype=bool)
        for a in range(len(act)):
            knn[a, np.argsort(d[a])[:4]] = True
        assert np.array_equal(adj[e][np.ix_(act, act)], knn & knn.T)


def test_inactive_robots_have_no_edges_and_slots():
    adj = small_world_adjacency(12, np.random.default_rng(0))
    active = np.ones(12, dtype=bool)
    active[[2, 5]] = False
    restricted = restrict_to_active(adj, active)
    assert not restricted[[2, 5]].any() and not restricted[:, [2, 5]].any()
    idx, mask = neighbour_slots(restricted)
    assert idx.shape == (12, MAX_DEGREE) and not mask[[2, 5]].any()
    for i in range(12):
        assert set(idx[i][mask[i]]) == set(np.flatnonzero(restricted[i]))


def test_unknown_graph_one_line_error():
    with pytest.raises(ValueError) as err:
        get_graph("complete")
    message = str(err.value)
    assert "\n" not in message
    for name in ("small_world", "ring", "mutual_knn"):
        assert name in message
