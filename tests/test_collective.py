"""Collective quantities on analytic states."""

import numpy as np
import pytest

from physics_server.collective import (QUANTITY_INDEX, QUANTITY_NAMES, QUANTITY_SCALES, R_COLLIDE,
                                       R_PROX, collective_state, regime_spread, utility)
from physics_server.units import V_MAX

Q = QUANTITY_INDEX


def _flock_q(n):
    return np.tile([1.0, 0.0], (n, 1))


def _ring(n, radius=0.2, centre=(0.5, 0.5)):
    ang = 2 * np.pi * np.arange(n) / n
    pos = np.asarray(centre) + radius * np.stack([np.cos(ang), np.sin(ang)], -1)
    vel = np.stack([-np.sin(ang), np.cos(ang)], -1)  # counter-clockwise, speed 1
    return pos, vel


def test_names_and_scales():
    assert QUANTITY_NAMES == ("polarization", "target_alignment", "cohesion", "dispersion",
                              "angular_momentum", "connectivity", "cluster_count",
                              "collision_fraction", "mean_speed", "task_score")
    assert QUANTITY_SCALES.shape == (10,) and np.all(QUANTITY_SCALES > 0)


def test_aligned_flock():
    pos = 0.4 + 0.05 * np.stack(np.meshgrid(np.arange(4), np.arange(4)), -1).reshape(-1, 2)
    vel = np.tile([1.0, 0.0], (16, 1))
    q = collective_state(pos, vel, np.ones(16, bool), _flock_q(16), "flocking")
    assert q.shape == (10,) and q.dtype == np.float32
    assert q[Q["polarization"]] == pytest.approx(1.0, abs=1e-6)
    assert q[Q["target_alignment"]] == pytest.approx(1.0, abs=1e-6)
    assert q[Q["task_score"]] == pytest.approx(1.0, abs=1e-6)
    assert q[Q["connectivity"]] == pytest.approx(1.0) and q[Q["cluster_count"]] == 0.0
    assert q[Q["collision_fraction"]] == 0.0
    assert q[Q["mean_speed"]] == pytest.approx(1.0 / V_MAX)
    assert q[Q["cohesion"]] == pytest.approx(1.0 - 0.05 / R_PROX, abs=1e-6)
    assert q[Q["angular_momentum"]] < 0.3
    # Flying backwards: polarization still 1, target alignment and task score 0.
    back = collective_state(pos, -vel, np.ones(16, bool), _flock_q(16), "flocking")
    assert back[Q["polarization"]] == pytest.approx(1.0) and back[Q["target_alignment"]] == pytest.approx(0.0)
    assert back[Q["task_score"]] == 0.0


def test_polarization_reads_headings_not_speeds():
    # Aligned robots at different speeds are perfectly polarized; one fast robot must not dominate
    # two slow ones heading the other way.
    pos = 0.4 + 0.05 * np.stack([np.arange(3), np.zeros(3)], -1)
    aligned = np.array([[0.2, 0.0], [1.0, 0.0], [2.5, 0.0]])
    q = collective_state(pos, aligned, np.ones(3, bool), _flock_q(3), "flocking")
    assert q[Q["polarization"]] == pytest.approx(1.0, abs=1e-6)
    mixed = np.array([[3.0, 0.0], [-0.1, 0.0], [-0.1, 0.0]])
    q = collective_state(pos, mixed, np.ones(3, bool), _flock_q(3), "flocking")
    assert q[Q["polarization"]] == pytest.approx(1.0 / 3.0, abs=1e-6)


def test_rotating_ring():
    pos, vel = _ring(24)
    q = collective_state(pos, vel, np.ones(24, bool), _flock_q(24))
    assert q[Q["angular_momentum"]] == pytest.approx(1.0, abs=1e-5)
    assert q[Q["polarization"]] == pytest.approx(0.0, abs=1e-5)
    assert q[Q["dispersion"]] == pytest.approx(0.2, abs=1e-5)
    # the milling order parameter is |.|: a clockwise mill is as ordered as a counter-clockwise one
    q = collective_state(pos, -vel, np.ones(24, bool), _flock_q(24))
    assert q[Q["angular_momentum"]] == pytest.approx(1.0, abs=1e-5)


def test_two_far_clusters():
    n = 10
    left = np.array([0.1, 0.5]) + 0.03 * np.stack([np.arange(5), np.zeros(5)], -1)
    right = np.array([0.8, 0.5]) + 0.03 * np.stack([np.arange(5), np.zeros(5)], -1)
    pos = np.concatenate([left, right])
    vel = np.tile([0.0, 1.0], (n, 1))
    q = collective_state(pos, vel, np.ones(n, bool), _flock_q(n), "flocking")
    assert q[Q["connectivity"]] == pytest.approx(0.5)
    assert q[Q["cluster_count"]] == pytest.approx(1.0 / (n - 1))
    # Three clusters of sizes 5, 3, 2 -> largest 5/10, (3-1)/(10-1).
    pos3 = pos.copy()
    pos3[8:] += [0.0, 0.4]
    q3 = collective_state(pos3, vel, np.ones(n, bool), _flock_q(n), "flocking")
    assert q3[Q["connectivity"]] == pytest.approx(0.5) and q3[Q["cluster_count"]] == pytest.approx(2 / 9)


def test_touching_pair_collision_fraction():
    pos, vel = _ring(8, radius=0.3)
    pos[1] = pos[0] + [R_COLLIDE / 2, 0.0]
    q = collective_state(pos, vel, np.ones(8, bool), _flock_q(8))
    assert q[Q["collision_fraction"]] == pytest.approx(2 / 8)


def test_permutation_invariance_and_inactive_ignored():
    rng = np.random.default_rng(5)
    pos = rng.uniform(0.2, 0.5, size=(15, 2))
    vel = rng.normal(size=(15, 2))
    tq = rng.normal(0, 0.2, size=(15, 2))
    act = np.ones(15, bool)
    base = collective_state(pos, vel, act, tq, "formation")
    perm = rng.permutation(15)
    np.testing.assert_allclose(collective_state(pos[perm], vel[perm], act, tq[perm], "formation"),
                               base, atol=1e-6)
    # Add inactive robots anywhere (even colliding): nothing changes.
    extra_pos = np.concatenate([pos, pos[:3] + 1e-4, rng.uniform(size=(4, 2))])
    extra_vel = np.concatenate([vel, rng.normal(size=(7, 2))])
    extra_q = np.concatenate([tq, rng.normal(size=(7, 2))])
    extra_act = np.concatenate([act, np.zeros(7, bool)])
    np.testing.assert_allclose(collective_state(extra_pos, extra_vel, extra_act, extra_q, "formation"),
                               base, atol=1e-6)


def test_batched_equals_per_frame_and_task_inference():
    rng = np.random.default_rng(9)
    pos = rng.uniform(size=(3, 4, 11, 2))
    vel = rng.normal(size=(3, 4, 11, 2))
    act = rng.uniform(size=(3, 4, 11)) > 0.2
    tq = np.broadcast_to([1.0, 0.0], pos.shape).copy()
    tq[1] = rng.normal(0, 0.2, size=(4, 11, 2))  # episode 1 is a target task
    batched = collective_state(pos, vel, act, tq)
    assert batched.shape == (3, 4, 10)
    for e in range(3):
        task = "formation" if e == 1 else "flocking"
        for t in range(4):
            np.testing.assert_allclose(batched[e, t], collective_state(pos[e, t], vel[e, t], act[e, t],
                                                                       tq[e, t], task), atol=1e-6)


def test_target_task_score_and_empty_set():
    pos = np.full((4, 2), 0.5)
    pos += np.arange(4)[:, None] * [0.1, 0.0]
    tq = np.zeros((4, 2))
    q = collective_state(pos, np.zeros((4, 2)), np.ones(4, bool), tq, "coverage")
    assert q[Q["task_score"]] == pytest.approx(1.0)
    far = collective_state(pos, np.zeros((4, 2)), np.ones(4, bool), tq + [1.0, 1.0], "coverage")
    assert far[Q["task_score"]] == 0.0
    empty = collective_state(pos, np.ones((4, 2)), np.zeros(4, bool), tq, "coverage")
    assert np.all(empty == 0.0)
    with pytest.raises(ValueError, match="unknown task"):
        collective_state(pos, np.zeros((4, 2)), np.ones(4, bool), tq, "herding")


def test_utility_formula_and_regime_spread():
    q = np.zeros((2, 10))
    q[:, Q["task_score"]] = [0.8, 0.5]
    q[:, Q["connectivity"]] = [1.0, 0.5]
    q[:, Q["collision_fraction"]] = [0.0, 0.1]
    np.testing.assert_allclose(utility(q), [0.8, 0.5 - 0.25 - 0.2])
    labels = np.zeros((2, 200, 10))
    labels[0, :, Q["polarization"]] = 1.0
    labels[0, :, Q["connectivity"]] = 1.0
    labels[1, :, Q["angular_momentum"]] = 0.9
    labels[1, :, Q["connectivity"]] = np.linspace(1.0, 0.4, 200)
    spread = regime_spread(labels)
    assert spread["regime_fraction"] == {"flocking": 0.5, "milling": 0.5, "fragmented": 0.5,
                                         "losing_connectivity": 0.5}
