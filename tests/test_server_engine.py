"""The bus-free world engine (physics_server.server.SwarmEngine)."""

import numpy as np
import pytest

from physics_server.flocking import NOMINAL_GAINS, flocking_acceleration
from physics_server.pointmass import swarm_acceleration
from physics_server.observation import OBS_DIM
from physics_server.server import EngineConfig, EngineRecord, SwarmEngine


@pytest.fixture
def engine_factory():
    made = []

    def make(**kw):
        eng = SwarmEngine(EngineConfig(**{"n_robots": 4, "graph": "ring", **kw}))
        made.append(eng)
        return eng

    yield make
    for eng in made:
        eng.close()


def flocking_commands(view):
    """The flocking law per robot, from what the engine tells each robot (as a robot process would)."""
    cmds = {}
    for i in np.flatnonzero(view.active):
        mask = np.ones(len(view.neighbors[i]), dtype=bool)
        cmds[int(i)] = flocking_acceleration(view.rel_pos[i], view.rel_vel[i], mask,
                                             view.obs[i, 2:4], view.obs[i, 4:6],
                                             avoid_rel_pos=view.sensed_rel_pos[i], avoid_mask=view.sensed_mask[i])
    return cmds


@pytest.mark.parametrize("bad, match", [
    (dict(physics_hz=250), "not a whole multiple of control_hz"), (dict(control_hz=50), "not a whole multiple"),
    (dict(model_dt=0.11), "whole number of control ticks"), (dict(model_dt=0.01), "whole number of control ticks"),
    (dict(graph="nope"), "unknown graph"), (dict(task="nope"), "unknown task"),
    (dict(graph="small_world", n_robots=4), "needs N >= 5"), (dict(n_robots=1), "n_robots must be >= 2"),
    (dict(n_robots="8"), "n_robots must be int"), (dict(gui=1), "gui must be bool"),
    (dict(altitude_m="high"), "altitude_m must be float"), (dict(physics_hz=240.0), "physics_hz must be int"),
])
def test_config_rejects_bad_rates_and_names(bad, match):
    EngineConfig(n_robots=8)  # the base is valid, so each case fails for its own reason
    with pytest.raises(ValueError, match=match):
        EngineConfig(**{"n_robots": 8, **bad})


def test_config_rates_and_unknown_keys():
    cfg = EngineConfig.from_dict({"n_robots": 8})
    assert (cfg.physics_steps_per_tick, cfg.ticks_per_model_step) == (6, 4)
    assert EngineConfig(n_robots=8, physics_hz=480, control_hz=80, model_dt=0.05).ticks_per_model_step == 4
    with pytest.raises(ValueError, match="unknown engine config key"):
        EngineConfig.from_dict({"n_robots": 8, "physic_hz": 240})


def test_observe_contract(engine_factory):
    eng = engine_factory(n_robots=6, graph="ring")
    eng.reset(0)
    view = eng.observe()
    assert view.obs.shape == (6, OBS_DIM) and view.obs.dtype == np.float32
    assert view.model_step == 0 and view.sim_time == 0.0
    assert np.all(view.obs[:, 4:6] == [1.0, 0.0]) and np.all(view.obs[:, 6] == 1.0)
    assert np.all((view.obs[:, :2] > 0) & (view.obs[:, :2] < 1))
    assert np.array_equal(view.adjacency, view.adjacency.T) and not view.adjacency.diagonal().any()
    for i in range(6):
        assert np.array_equal(view.neighbors[i], np.flatnonzero(view.adjacency[i]))
        assert len(view.neighbors[i]) == 2  # ring
        assert np.allclose(view.rel_pos[i], view.obs[view.neighbors[i], :2] - view.obs[i, :2], atol=1e-6)
        assert np.allclose(view.rel_vel[i], view.obs[view.neighbors[i], 2:4] - view.obs[i, 2:4], atol=1e-6)
        nearest = np.sort(np.linalg.norm(view.obs[:, :2] - view.obs[i, :2], axis=1))[1:5]
        assert np.allclose(np.linalg.norm(view.sensed_rel_pos[i], axis=1), nearest, atol=1e-6)


def test_view_feeds_the_flocking_law_like_the_point_mass_simulator(engine_factory):
    eng = engine_factory(n_robots=9, graph="small_world")
    eng.reset(6)
    for _ in range(3):
        eng.apply(np.random.default_rng(0).uniform(-2, 2, size=(9, 2)))
        eng.advance_model_step()
    eng.deactivate(4)
    view = eng.observe()
    assert view.sensed_rel_pos.shape == (9, 4, 2) and view.sensed_mask.shape == (9, 4)
    assert not view.sensed_mask[4].any() and view.sensed_mask[[0, 1, 2, 3, 5, 6, 7, 8]].all()
    per_robot = flocking_commands(view)
    obs = view.obs.astype(np.float64)[None]
    batched = swarm_acceleration(obs[..., 0:2], obs[..., 2:4], obs[..., 4:6], view.active[None],
                                 view.adjacency[None], NOMINAL_GAINS, 4)[0]  # [N, 2]
    for i, acc in per_robot.items():
        assert np.allclose(acc, batched[i], atol=1e-5)


def test_hover_with_zero_commands_holds_altitude_and_place(engine_factory):
    eng = engine_factory(walls=False)
    eng.reset(1)
    start = eng.observe().obs[:, :2].copy()
    for _ in range(20):  # 2 s
        eng.advance_model_step()
    rec = eng.record
    assert rec.positions.shape == (21, 4, 2)
    assert np.max(np.abs(rec.altitude_m - 1.0)) < 0.03
    assert np.max(np.abs(rec.positions[-1] - start)) * eng.config.arena_side_m < 0.03


def test_velocity_set_point_is_tracked(engine_factory):
    eng = engine_factory(n_robots=3, walls=False)
    eng.reset(2)
    v_target = np.array([0.8, -0.6])  # normalised, |v| = 1.0 (0.3 m/s)
    eng.apply(np.tile(v_target / eng.config.model_dt, (3, 1)))  # from rest: v_sp = 0 + a * dt
    for _ in range(10):  # 1 s, no new command: the set-point is kept
        eng.advance_model_step()
    vel = eng.observe().obs[:, 2:4]
    assert np.allclose(vel, v_target, atol=0.05)
    assert np.max(np.abs(eng.record.altitude_m - 1.0)) < 0.05


def test_speed_is_clipped_to_v_max(engine_factory):
    eng = engine_factory(n_robots=3, walls=False, v_max=1.5)
    eng.reset(2)
    eng.apply(np.array([[100.0, 0.0], [0.0, 100.0], [-70.0, 70.0]]))
    for _ in range(15):
        eng.advance_model_step()
    speed = np.linalg.norm(eng.observe().obs[:, 2:4], axis=1)
    assert np.allclose(speed, 1.5, atol=0.08)


def test_missing_commands_keep_previous_and_bad_commands_are_rejected(engine_factory):
    eng = engine_factory()
    eng.reset(3)
    eng.apply({0: (1.0, 0.0), 1: (0.0, 2.0)})
    eng.apply([None, (0.5, 0.5), None, None])
    eng.advance_model_step()
    assert np.allclose(eng.record.commands[-1], [[1.0, 0.0], [0.5, 0.5], [0.0, 0.0], [0.0, 0.0]])
    for bad in ({7: (0.0, 0.0)}, {0: (np.nan, 0.0)}, {0: (1.0, 2.0, 3.0)}, np.zeros((3, 2)), [None] * 3, "x"):
        with pytest.raises(ValueError):
            eng.apply(bad)


def _run_episode(engine, seed, steps=8, kill_at=4):
    engine.reset(seed)
    for k in range(steps):
        engine.apply(flocking_commands(engine.observe()))
        if k == kill_at:
            engine.deactivate(1)
        engine.advance_model_step()
    return engine.record


def test_engine_is_deterministic_for_the_same_seed(engine_factory):
    a = _run_episode(engine_factory(n_robots=5, graph="mutual_knn"), 11)
    b = _run_episode(engine_factory(n_robots=5, graph="mutual_knn"), 11)
    c = _run_episode(engine_factory(n_robots=5, graph="mutual_knn"), 12)
    for name in ("positions", "velocities", "altitude_m", "commands", "active", "adjacency", "quantities",
                 "utility", "task_vectors"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.positions, c.positions)
    # The same engine reused for a second episode repeats the first one exactly.
    eng = engine_factory(n_robots=5, graph="mutual_knn")
    _run_episode(eng, 12)
    assert np.array_equal(_run_episode(eng, 11).positions, a.positions)


def test_deactivated_robot_lands_and_leaves_the_swarm(engine_factory, tmp_path):
    eng = engine_factory(n_robots=5, graph="small_world")  # N = 5: complete graph
    eng.reset(5)
    eng.advance_model_step()
    eng.deactivate(2)
    for _ in range(30):  # 3 s: 1 m at 0.5 m/s, then motors off
        eng.apply(flocking_commands(eng.observe()))
        eng.advance_model_step()
    view = eng.observe()
    assert not view.active[2] and np.all(view.obs[2] == 0.0)
    assert len(view.neighbors[2]) == 0 and not view.adjacency[:, 2].any()
    assert all(2 not in ids for ids in view.neighbors)
    rec = eng.record
    assert rec.altitude_m[-1, 2] < 0.05 and np.all(np.abs(rec.altitude_m[-1, [0, 1, 3, 4]] - 1.0) < 0.05)
    assert rec.active[1].all() and not rec.active[-1, 2]
    q, u = eng.collective()
    assert q.shape == (10,) and np.isfinite(u)
    assert np.allclose(rec.quantities[-1], q) and rec.utility[-1] == pytest.approx(u)
    # Save / load round trip.
    path = tmp_path / "episode.npz"
    rec.save(path)
    back = EngineRecord.load(path)
    assert np.array_equal(back.positions, rec.positions) and np.array_equal(back.adjacency, rec.adjacency)
    np.savez(tmp_path / "other.npz", x=np.zeros(1))
    with pytest.raises(ValueError, match="not an engine record"):
        EngineRecord.load(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    np.save(tmp_path / "plain.npy", np.zeros(3))
    for bad in (tmp_path / "junk.npz", tmp_path / "missing.npz", tmp_path / "plain.npy"):
        with pytest.raises(ValueError, match="cannot read engine record"):
            EngineRecord.load(bad)


def test_formation_task_vectors_point_to_targets(engine_factory):
    eng = engine_factory(n_robots=6, task="formation")
    eng.reset(4)
    view = eng.observe()
    rec = eng.record
    assert np.isfinite(rec.targets).all()
    assert np.allclose(view.obs[:, 4:6], rec.targets - view.obs[:, :2], atol=1e-5)


def test_engine_requires_reset(engine_factory):
    eng = engine_factory()
    with pytest.raises(RuntimeError):
        eng.observe()


def test_applying_every_control_tick_equals_applying_once_per_step(engine_factory):
    commands = np.random.default_rng(7).uniform(-2, 2, size=(5, 4, 2))  # [steps, N, 2]
    once, every = engine_factory(), engine_factory()
    for eng in (once, every):
        eng.reset(8)
    for cmd in commands:
        once.apply(cmd)
        once.advance_model_step()
        for _ in range(every.config.ticks_per_model_step):  # the server node applies at 40 Hz
            every.apply(cmd)
            every.advance_control_tick()
    assert every.model_step == once.model_step == 5
    assert np.array_equal(once.record.positions, every.record.positions)
