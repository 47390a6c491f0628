"""Batched point-mass simulator: contract shapes, determinism, active set, labels."""

import numpy as np
import pytest

from physics_server.collective import collective_state
from physics_server.flocking import FlockingGains
from physics_server.graphs import MAX_DEGREE
from physics_server.observation import OBS_DIM, build_observation
from physics_server.pointmass import EpisodeBatch, PointMassConfig, simulate
from physics_server.units import DT

SHORT = PointMassConfig(steps=40)


def _batch(task="formation", graph="small_world", n=10, e=4, seed=0, cfg=SHORT):
    return simulate(cfg, task=task, n_robots=n, graph=graph, n_episodes=e,
                    rng=np.random.default_rng(seed))


def test_defaults_follow_the_paper():
    cfg = PointMassConfig()
    assert (cfg.steps, cfg.dt, cfg.process_noise) == (200, DT, 0.02)
    nominal = FlockingGains()
    for (lo, hi), g in zip((cfg.alignment_range, cfg.cohesion_range, cfg.separation_range,
                            cfg.cruise_range),
                           (nominal.alignment, nominal.cohesion, nominal.separation, nominal.cruise)):
        assert lo <= g <= hi


@pytest.mark.parametrize("task", ["flocking", "formation", "coverage"])
@pytest.mark.parametrize("graph", ["small_world", "ring", "mutual_knn"])
def test_contract_fields(task, graph):
    b = _batch(task, graph, n=10, e=3)
    e, t, n = 3, SHORT.steps, 10
    expected = {"positions": ((e, t, n, 2), np.float32), "velocities": ((e, t, n, 2), np.float32),
                "task_vectors": ((e, t, n, 2), np.float32), "active": ((e, t, n), np.bool_),
                "adjacency": ((e, t, n, n), np.bool_), "targets": ((e, n, 2), np.float32),
                "labels": ((e, t, 10), np.float32), "gains": ((e, 4), np.float32)}
    assert set(expected) == set(EpisodeBatch.__dataclass_fields__)
    for name, (shape, dtype) in expected.items():
        arr = getattr(b, name)
        assert arr.shape == shape and arr.dtype == dtype, name
    adj = b.adjacency
    assert np.array_equal(adj, np.swapaxes(adj, -1, -2))
    assert not np.any(np.diagonal(adj, axis1=-2, axis2=-1))
    assert not np.any(adj & ~(b.active[..., :, None] & b.active[..., None, :]))
    assert adj.sum(axis=-1).max() <= MAX_DEGREE
    assert np.all((b.positions >= 0) & (b.positions <= 1))
    assert np.isnan(b.targets).all() == (task == "flocking")
    obs = b.observations()
    assert obs.shape == (e, t, n, OBS_DIM) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs, build_observation(b.positions, b.velocities,
                                                         b.task_vectors, b.active))


def test_deterministic_given_generator():
    a, b = _batch(seed=3), _batch(seed=3)
    for name in EpisodeBatch.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    c = _batch(seed=4)
    assert not np.array_equal(a.positions, c.positions)


def test_labels_are_collective_state_of_each_frame():
    b = _batch("coverage", "mutual_knn", n=12, e=2)
    np.testing.assert_allclose(
        b.labels, collective_state(b.positions, b.velocities, b.active, b.task_vectors, "coverage"),
        atol=1e-6)
    q = b.task_vectors[:, 0]
    np.testing.assert_allclose(q, np.where(b.active[:, 0, :, None], b.targets - b.positions[:, 0], 0),
                               atol=1e-6)


def test_dropout_freezes_and_hides_robots():
    cfg = PointMassConfig(steps=60, dropout_episode_prob=1.0, dropout_max_fraction=0.3,
                          rejoin_prob=0.0)
    b = _batch("flocking", "small_world", n=10, e=5, cfg=cfg)
    inactive = ~b.active
    assert inactive.any()
    assert np.all(b.velocities[inactive] == 0) and np.all(b.task_vectors[inactive] == 0)
    assert np.all(b.observations()[inactive] == 0)
    # Dropped robots stay where they stopped (no rejoin configured).
    e, t, i = np.argwhere(inactive[:, :-1] & inactive[:, 1:])[0]
    np.testing.assert_array_equal(b.positions[e, t, i], b.positions[e, t + 1, i])


def test_robots_move_by_their_velocity():
    cfg = PointMassConfig(steps=30, dropout_episode_prob=0.0)
    b = _batch("flocking", "ring", n=10, e=2, cfg=cfg)
    from physics_server.units import V_REF
    step = b.positions[:, 1:] - b.positions[:, :-1]  # [E, T-1, N, 2]
    interior = np.all((b.positions[:, 1:] > 0) & (b.positions[:, 1:] < 1), axis=-1)
    np.testing.assert_allclose(step[interior], (DT * V_REF * b.velocities[:, 1:])[interior], atol=1e-6)


def test_bad_inputs_are_clear_errors():
    with pytest.raises(ValueError, match="unknown graph"):
        simulate(SHORT, task="flocking", n_robots=10, graph="star", n_episodes=1,
                 rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown task"):
        simulate(SHORT, task="herding", n_robots=10, graph="ring", n_episodes=1,
                 rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown PointMassConfig key"):
        PointMassConfig.from_dict({"steps": 10, "noise": 0.1})
    with pytest.raises(ValueError):
        PointMassConfig(process_noise=-1.0)
    cfg = PointMassConfig.from_dict({"steps": 10, "cohesion_range": [0.1, 0.2]})
    assert cfg.cohesion_range == (0.1, 0.2)
    assert PointMassConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("graph", ["small_world", "mutual_knn"])
def test_simulate_episodes_rows_equal_single_episode_calls(graph):
    from physics_server.pointmass import simulate_episodes

    seeds = [21, 22, 23]
    batch = simulate_episodes(SHORT, task="coverage", n_robots=10, graph=graph,
                              rngs=[np.random.default_rng(s) for s in seeds])
    for row, seed in enumerate(seeds):
        one = _batch("coverage", graph, n=10, e=1, seed=seed)
        for name in EpisodeBatch.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(batch, name)[row], getattr(one, name)[0])
