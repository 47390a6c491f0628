"""The fast simulator paths equal the plain formulations they replace.

- ``fast_step`` / ``advance`` (x / y planes, separation over close pairs) equals the slot
  formulation ``integrate(swarm_acceleration(...))`` to float rounding, including dropouts,
  crowded robots (more close robots than n_avoid), walls, per-episode gains and n_avoid 0 / 2 / 4;
- ``collective_state`` (squared distances, parked inactive robots, one CSR graph) equals a
  per-frame reference written with plain distances and scipy per frame;
- ``simulate_episodes`` rows stay bit-identical to per-episode ``simulate`` calls.
"""

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

from physics_server.collective import R_COLLIDE, R_PROX, collective_state
from physics_server.flocking import FlockingGains
from physics_server.graphs import mutual_knn_adjacency, restrict_to_active, small_world_adjacency
from physics_server.pointmass import (EpisodeBatch, PointMassConfig, advance, integrate, simulate,
                                      simulate_episodes, swarm_acceleration)
from physics_server.units import V_MAX


def _states(seed, n_ep=6, n=12, crowded=True):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, 1.0, size=(n_ep, n, 2))  # [E, N, 2] (some inside the wall band)
    if crowded:  # episode 0: a tight cluster, so robots have more close robots than n_avoid
        pos[0] = 0.5 + rng.normal(0.0, 0.01, size=(n, 2))
    vel = rng.normal(0.0, 1.0, size=(n_ep, n, 2))
    active = rng.uniform(size=(n_ep, n)) < 0.8
    active[0] = True
    active_next = active & (rng.uniform(size=(n_ep, n)) < 0.9)
    q = np.where(active[..., None], rng.normal(0.0, 0.3, size=(n_ep, n, 2)), 0.0)
    gains = FlockingGains(*(rng.uniform(0.0, 2.0, size=(n_ep, 1)) for _ in range(5)))
    impulse = rng.normal(0.0, 0.02, size=(n_ep, n, 2))
    return rng, pos, vel, active, active_next, q, gains, impulse


@pytest.mark.parametrize("n_avoid", [0, 2, 4])
@pytest.mark.parametrize("graph", ["small_world", "mutual_knn"])
def test_fast_step_equals_slot_formulation(n_avoid, graph):
    rng, pos, vel, active, active_next, q, gains, impulse = _states(n_avoid)
    if graph == "small_world":
        adj = restrict_to_active(np.stack([small_world_adjacency(pos.shape[1], rng)
                                           for _ in range(pos.shape[0])]), active)
    else:
        adj = mutual_knn_adjacency(pos, active)
    acc = swarm_acceleration(pos, vel, q, active, adj, gains, n_avoid)
    ref_pos, ref_vel = integrate(pos, vel, acc, active, active_next, impulse, 0.1)
    new_pos, new_vel = advance(pos, vel, q, active, active_next, adj, gains, impulse, 0.1, n_avoid)
    np.testing.assert_allclose(new_pos, ref_pos, rtol=0, atol=1e-12)
    np.testing.assert_allclose(new_vel, ref_vel, rtol=0, atol=1e-12)
    assert np.all(new_vel[~(active & active_next)] == 0)


def test_crowded_rows_use_only_the_nearest():
    """A robot with many close robots is pushed by its n_avoid nearest only (as the slots)."""
    _, pos, vel, active, active_next, q, gains, impulse = _states(9, n_ep=1, n=10)
    adj = np.zeros((1, 10, 10), dtype=bool)
    for n_avoid in (1, 3):
        acc = swarm_acceleration(pos, vel, q, active, adj, gains, n_avoid)
        ref = integrate(pos, vel, acc, active, active_next, impulse, 0.1)
        new = advance(pos, vel, q, active, active_next, adj, gains, impulse, 0.1, n_avoid)
        np.testing.assert_allclose(np.concatenate(new, -1), np.concatenate(ref, -1), atol=1e-12)
    full = advance(pos, vel, q, active, active_next, adj, gains, impulse, 0.1, 9)
    assert not np.allclose(full[1], new[1])  # the limit matters in this cluster


def _reference_labels(pos, vel, active, q):
    """Collective state of frames [F, N, 2] written per frame with plain distances."""
    out = np.zeros((len(active), 10))
    for f, (p, v, a, tq) in enumerate(zip(pos.astype(np.float64), vel.astype(np.float64),
                                          active, q.astype(np.float64))):
        idx = np.flatnonzero(a)
        if len(idx) == 0:
            continue
        p, v, tq = p[idx], v[idx], tq[idx]
        dist = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.diag(np.full(len(idx), np.inf))
        nearest = dist.min(axis=-1)
        n_comp, lab = connected_components(dist < R_PROX, directed=False)
        out[f, 2] = np.clip(1.0 - nearest / R_PROX, 0.0, 1.0).mean()
        out[f, 5] = np.bincount(lab).max() / len(idx)
        out[f, 6] = (n_comp - 1.0) / (len(idx) - 1.0) if len(idx) > 1 else 0.0
        out[f, 7] = (nearest < R_COLLIDE).mean()
        out[f, 8] = np.linalg.norm(v, axis=-1).mean() / V_MAX
    return out


def test_collective_pair_quantities_equal_per_frame_reference():
    rng = np.random.default_rng(3)
    f, n = 40, 9
    pos = rng.uniform(0.2, 0.8, size=(f, n, 2)).astype(np.float32)
    vel = rng.normal(size=(f, n, 2)).astype(np.float32)
    active = rng.uniform(size=(f, n)) < 0.7
    active[0], active[1], active[2] = False, True, np.arange(n) == 4  # empty, full, one robot
    vel[~active] = 0
    q = np.where(active[..., None], rng.normal(size=(f, n, 2)), 0).astype(np.float32)
    got = collective_state(pos, vel, active, q, "formation")
    ref = _reference_labels(pos, vel, active, q)
    for k in (2, 5, 6, 7, 8):
        np.testing.assert_allclose(got[:, k], ref[:, k], atol=1e-6, err_msg=str(k))


@pytest.mark.parametrize("task,graph", [("flocking", "ring"), ("formation", "mutual_knn")])
def test_simulate_episodes_bit_identical_with_dropouts(task, graph):
    cfg = PointMassConfig(steps=30, dropout_episode_prob=1.0, kick_episode_prob=1.0)
    seeds = [5, 6, 7, 8]
    batch = simulate_episodes(cfg, task=task, n_robots=11, graph=graph,
                              rngs=[np.random.default_rng(s) for s in seeds])
    for row, seed in enumerate(seeds):
        one = simulate(cfg, task=task, n_robots=11, graph=graph, n_episodes=1,
                       rng=np.random.default_rng(seed))
        for name in EpisodeBatch.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(batch, name)[row], getattr(one, name)[0], name)


@pytest.mark.parametrize("n", [2, 3, 5])
def test_tiny_mutual_knn_swarms(n):
    """Fewer robots than k + 1: the kNN uses every other robot, degrees stay within bounds."""
    b = simulate(PointMassConfig(steps=5), task="coverage", n_robots=n, graph="mutual_knn",
                 n_episodes=2, rng=np.random.default_rng(n))
    assert b.adjacency.sum(axis=-1).max() <= min(4, n - 1)
    assert np.array_equal(b.adjacency[:, 0], mutual_knn_adjacency(b.positions[:, 0], b.active[:, 0]))
