"""World behaviour that states which do not stress it would not show: small-world rewiring, the
radius of gyration, unit task vectors, wall stops, the velocity set-point anchored on v_t and
altitude recovery (physics_server's source is frozen; these only test it)."""

from __future__ import annotations


import numpy as np
import pytest


@pytest.mark.parametrize("n", [18, 36, 72, 108])
def test_small_world_is_substantially_rewired(n):
    # one swap (n_swaps = 1) passed "not the lattice"; about half the edges are long-range.
    import networkx as nx

    from physics_server.graphs import ring_lattice, small_world_adjacency

    adj = small_world_adjacency(n, np.random.default_rng(7))
    lattice = ring_lattice(n, 2)
    assert (adj & ~lattice).sum() / adj.sum() > 0.25
    path = nx.average_shortest_path_length
    assert path(nx.from_numpy_array(adj.astype(int))) < 0.9 * path(nx.from_numpy_array(lattice.astype(int)))


def test_dispersion_is_the_radius_of_gyration_and_alignment_uses_unit_vectors():
    from physics_server.collective import QUANTITY_INDEX as Q
    from physics_server.collective import collective_state

    pos = np.array([[0.4, 0.5], [0.6, 0.5], [0.2, 0.5], [0.8, 0.5]])  # |r| = 0.1, 0.1, 0.3, 0.3
    direction = np.array([[0.6, 0.8]] * 4)
    vel = direction * np.array([[0.3], [2.0], [1.0], [0.7]])  # aligned, different speeds
    tq = direction * np.array([[0.05], [0.5], [2.0], [0.2]])  # task vectors of different lengths
    q = collective_state(pos, vel, np.ones(4, bool), tq, "formation")
    assert q[Q["dispersion"]] == pytest.approx(np.sqrt(0.05), abs=1e-6)  # RMS, not the mean 0.2
    assert q[Q["target_alignment"]] == pytest.approx(1.0, abs=1e-6)  # cos with unit q
    assert q[Q["polarization"]] == pytest.approx(1.0, abs=1e-6)  # unit headings, not raw velocities


@pytest.mark.parametrize("formulation", ["fast", "slot"])
def test_a_robot_that_hits_a_wall_loses_that_velocity_component(formulation):
    # Both step formulations: a state that leaves the arena exercises the wall stop.
    from physics_server.flocking import FlockingGains
    from physics_server.pointmass import advance, integrate, swarm_acceleration

    pos = np.array([[[0.9995, 0.5], [0.5, 0.0005], [0.5, 0.5]]])  # [1, 3, 2]: 0.003 per step at |v| = 1
    vel = np.array([[[1.0, 0.5], [0.5, -1.0], [0.2, 0.1]]])
    q = np.zeros_like(pos)
    active = np.ones((1, 3), bool)
    adj = np.zeros((1, 3, 3), bool)
    gains = FlockingGains(0.0, 0.0, 0.0, 0.0, 0.0)
    impulse = np.zeros_like(pos)
    if formulation == "fast":
        new_pos, new_vel = advance(pos, vel, q, active, active, adj, gains, impulse, 0.1, 0)
    else:
        acc = swarm_acceleration(pos, vel, q, active, adj, gains, 0)
        new_pos, new_vel = integrate(pos, vel, acc, active, active, impulse, 0.1)
    assert new_pos[0, 0, 0] == 1.0 and new_vel[0, 0, 0] == 0.0 and new_vel[0, 0, 1] != 0.0
    assert new_pos[0, 1, 1] == 0.0 and new_vel[0, 1, 1] == 0.0 and new_vel[0, 1, 0] != 0.0
    assert np.all(new_vel[0, 2] != 0.0)  # inside: keeps moving


@pytest.fixture
def engine():
    from physics_server.server import EngineConfig, SwarmEngine

    eng = SwarmEngine(EngineConfig(n_robots=3, graph="ring", walls=False))
    yield eng
    eng.close()


def test_zero_acceleration_keeps_the_velocity(engine):
    # v_sp = a * dt (not v_t + a * dt) stopped the drone when the command went to zero.
    engine.reset(2)
    v_target = np.array([0.8, -0.6])
    engine.apply(np.tile(v_target / engine.config.model_dt, (3, 1)))
    for _ in range(10):
        engine.advance_model_step()
    for _ in range(10):  # no acceleration: the velocity set-point is the velocity of each boundary
        engine.apply(np.zeros((3, 2)))
        engine.advance_model_step()
    assert np.allclose(engine.observe().obs[:, 2:4], v_target, atol=0.1)


def test_altitude_is_recovered_after_a_disturbance(engine):
    # a z set-point equal to the current height holds whatever height the drone is at.
    import pybullet as p

    engine.reset(1)
    world = engine._world
    pos, quat = p.getBasePositionAndOrientation(world.drone_ids[0], physicsClientId=world.client)
    p.resetBasePositionAndOrientation(world.drone_ids[0], [pos[0], pos[1], 0.7], quat, physicsClientId=world.client)
    world.read_states()
    for _ in range(30):  # 3 s
        engine.advance_model_step()
    assert abs(engine.record.altitude_m[-1, 0] - engine.config.altitude_m) < 0.05
