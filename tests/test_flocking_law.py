"""The flocking law: single-robot calls equal the batched rows; per-robot gains; basic terms."""

import numpy as np
import pytest

from physics_server.flocking import (NOMINAL_GAINS, R_SEP, V_CRUISE, WALL_MARGIN, FlockingGains,
                                     arena_containment_acceleration, flocking_acceleration)
from physics_server.graphs import mutual_knn_adjacency, restrict_to_active, small_world_adjacency
from physics_server.pointmass import swarm_acceleration


def _state(n_ep=3, n=12, seed=0):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.2, 0.6, size=(n_ep, n, 2))
    vel = rng.normal(0.0, 1.0, size=(n_ep, n, 2))
    q = rng.normal(0.0, 0.3, size=(n_ep, n, 2))
    active = rng.uniform(size=(n_ep, n)) > 0.2
    return rng, pos, vel, q, active


def _single_robot_inputs(pos, vel, active, adj, e, i, n_avoid):
    """What a robot process would sense: its neighbours in index order, its n_avoid nearest."""
    nbrs = [j for j in range(adj.shape[-1]) if adj[e, i, j]]
    rel_pos = np.zeros((4, 2))
    rel_vel = np.zeros((4, 2))
    mask = np.zeros(4, dtype=bool)
    for slot, j in enumerate(nbrs):
        rel_pos[slot] = pos[e, j] - pos[e, i]
        rel_vel[slot] = vel[e, j] - vel[e, i]
        mask[slot] = True
    others = [j for j in range(pos.shape[1]) if j != i and active[e, j]]
    others.sort(key=lambda j: (float(((pos[e, j] - pos[e, i]) ** 2).sum()), j))
    m = min(n_avoid, pos.shape[1] - 1)
    avoid = np.zeros((m, 2))
    avoid_mask = np.zeros(m, dtype=bool)
    for slot, j in enumerate(others[:m]):
        avoid[slot] = pos[e, j] - pos[e, i]
        avoid_mask[slot] = True
    return rel_pos, rel_vel, mask, avoid, avoid_mask


@pytest.mark.parametrize("graph", ["small_world", "mutual_knn"])
def test_single_robot_call_equals_batched_row(graph):
    rng, pos, vel, q, active = _state()
    n_ep, n = active.shape
    if graph == "small_world":
        adj = restrict_to_active(np.stack([small_world_adjacency(n, rng) for _ in range(n_ep)]), active)
    else:
        adj = mutual_knn_adjacency(pos, active)
    gains_ep = rng.uniform(0.1, 2.0, size=(n_ep, 5))
    gains = FlockingGains(*(gains_ep[:, k:k + 1] for k in range(5)))
    batched = swarm_acceleration(pos, vel, q, active, adj, gains, n_avoid=4)  # [E, N, 2]
    for e in range(n_ep):
        for i in range(n):
            if not active[e, i]:
                continue
            rel_pos, rel_vel, mask, avoid, avoid_mask = _single_robot_inputs(pos, vel, active, adj, e, i, 4)
            single = flocking_acceleration(rel_pos, rel_vel, mask, vel[e, i], q[e, i],
                                           FlockingGains(*gains_ep[e]),
                                           avoid_rel_pos=avoid, avoid_mask=avoid_mask)
            np.testing.assert_allclose(single, batched[e, i], rtol=1e-10, atol=1e-12)


def test_per_robot_gain_arrays_match_scalar_calls():
    rng = np.random.default_rng(3)
    rel_pos = rng.normal(0, 0.05, size=(7, 4, 2))
    rel_vel = rng.normal(0, 1.0, size=(7, 4, 2))
    mask = rng.uniform(size=(7, 4)) > 0.3
    vel = rng.normal(0, 1, size=(7, 2))
    q = rng.normal(0, 0.3, size=(7, 2))
    cohesion = rng.uniform(0.0, 0.5, size=7)
    cruise = rng.uniform(0.1, 1.0, size=7)
    batched = flocking_acceleration(rel_pos, rel_vel, mask, vel, q,
                                    FlockingGains(cohesion=cohesion, cruise=cruise))
    for i in range(7):
        one = flocking_acceleration(rel_pos[i], rel_vel[i], mask[i], vel[i], q[i],
                                    FlockingGains(cohesion=cohesion[i], cruise=cruise[i]))
        np.testing.assert_allclose(one, batched[i], rtol=1e-12)


def test_terms_point_the_right_way():
    zero_q = np.zeros(2)
    # Cohesion: a lone far neighbour on +x, matching velocity -> pull towards +x.
    gains = FlockingGains(alignment=0.0, cohesion=1.0, separation=0.0, cruise=0.0, task=0.0)
    acc = flocking_acceleration(np.array([[0.2, 0.0]]), np.zeros((1, 2)), np.array([True]),
                                np.zeros(2), zero_q, gains)
    assert acc[0] > 0 and abs(acc[1]) < 1e-12
    # Separation: a neighbour closer than R_SEP on +x -> push towards -x; none beyond R_SEP.
    gains = FlockingGains(alignment=0.0, cohesion=0.0, separation=1.0, cruise=0.0, task=0.0)
    near = flocking_acceleration(np.array([[R_SEP / 2, 0.0]]), np.zeros((1, 2)), np.array([True]),
                                 np.zeros(2), zero_q, gains)
    far = flocking_acceleration(np.array([[R_SEP * 1.5, 0.0]]), np.zeros((1, 2)), np.array([True]),
                                np.zeros(2), zero_q, gains)
    assert near[0] < 0 and np.allclose(far, 0.0)
    # Cruise: a slow robot speeds up along its heading; a masked-out neighbour is ignored.
    gains = FlockingGains(alignment=0.0, cohesion=0.0, separation=0.0, cruise=1.0, task=0.0)
    acc = flocking_acceleration(np.array([[0.01, 0.0]]), np.ones((1, 2)), np.array([False]),
                                np.array([0.0, 0.5 * V_CRUISE]), zero_q, gains)
    np.testing.assert_allclose(acc, [0.0, 0.5 * V_CRUISE])
    # Task: flocking heading (1, 0) from rest -> accelerate along +x.
    gains = FlockingGains(alignment=0.0, cohesion=0.0, separation=0.0, cruise=0.0, task=1.0)
    acc = flocking_acceleration(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=bool),
                                np.zeros(2), np.array([1.0, 0.0]), gains)
    np.testing.assert_allclose(acc, [V_CRUISE, 0.0])


def test_gains_dict_rejects_unknown_keys_and_nominal_values():
    assert FlockingGains.from_dict({"cohesion": 0.2}).cohesion == 0.2
    with pytest.raises(ValueError, match=r"unknown flocking gains key\(s\): coherence "):
        FlockingGains.from_dict({"cohesion": 0.2, "coherence": 1.0})
    np.testing.assert_allclose(NOMINAL_GAINS.as_array(), [0.9, 0.12, 1.8, 0.55], rtol=1e-6)


def test_containment_only_near_walls():
    inside = arena_containment_acceleration(np.array([[0.5, 0.5], [WALL_MARGIN + 0.01, 0.9]]))
    assert np.allclose(inside, 0.0)
    edge = arena_containment_acceleration(np.array([0.0, 1.0]))
    assert edge[0] > 0 and edge[1] < 0
