"""Named worlds: v1 stays what it was, v2's speed scale and regime switches do what they say, and the
Crazyflie engine reads the default world's units (a model trained on its point-mass episodes flies
in swarm-run unchanged)."""

import dataclasses

import numpy as np
import pytest

from physics_server.engine_config import EngineConfig
from physics_server.pointmass import PointMassConfig, simulate
from physics_server.pointmass_draws import regime_schedule
from physics_server.server import SwarmEngine
from physics_server.tasks import get_task
from physics_server.units import DT, V_REF
from physics_server.worlds import DEFAULT_WORLD, V1, V2, WORLDS, get_world, label_std_scales
from training.data.config import DataConfig, paper, paper_v1, preset_of


def test_v1_is_the_point_mass_default_and_has_no_switches():
    assert V1.pointmass == PointMassConfig()
    assert V1.v_ref == V_REF and V1.pointmass.regime_switches == (0, 0)


def test_registry_and_one_line_error():
    assert set(WORLDS) == {"v1", "v2"} and get_world(DEFAULT_WORLD) is V2
    with pytest.raises(ValueError, match="unknown world 'v9' \\(known: v1, v2\\)"):
        get_world("v9")


def test_data_presets_name_their_world_and_old_manifests_read_as_v1():
    assert paper().world == "v2" and paper_v1().world == "v1"
    recorded = paper_v1().to_dict()
    del recorded["world"]  # a manifest written before worlds were named
    assert DataConfig.from_dict(recorded) == paper_v1()
    assert preset_of(recorded) == "paper-v1" and preset_of(paper().to_dict()) == "paper"


@pytest.mark.parametrize("v_ref", [0.03, 0.15])
def test_positions_advance_by_dt_v_ref_v(v_ref):
    cfg = PointMassConfig(steps=30, v_ref=v_ref, process_noise=0.0, kick_episode_prob=0.0)
    b = simulate(cfg, task="flocking", n_robots=8, graph="ring", n_episodes=2, rng=np.random.default_rng(1))
    step = b.positions[:, 1:] - b.positions[:, :-1]  # [E, T-1, N, 2]
    interior = ((b.positions[:, 1:] > 0.0) & (b.positions[:, 1:] < 1.0)).all(-1, keepdims=True)
    interior = np.broadcast_to(interior, step.shape)
    np.testing.assert_allclose(step[interior], (DT * v_ref * b.velocities[:, 1:])[interior], atol=1e-6)


def _schedule(cfg, task="flocking", seed=0):
    spec = get_task(task)
    return regime_schedule(cfg, spec, "flock", np.array([0.9, 0.12, 1.8, 0.55]), 0.3,
                           np.random.default_rng(seed))


def test_regime_switches_are_spaced_and_piecewise_constant():
    cfg = dataclasses.replace(V2.pointmass, task_switch_prob=1.0)
    for seed in range(20):
        law = _schedule(cfg, seed=seed)["law_gains"]  # [T, 5]
        changes = np.flatnonzero(np.any(law[1:] != law[:-1], axis=1)) + 1  # frames a new regime starts
        lo, hi = cfg.regime_switches
        assert len(changes) <= hi  # a redrawn regime may rarely repeat exactly (nominal gains)
        frames = np.concatenate([[0], changes, [cfg.steps]])
        assert np.all(np.diff(frames) >= cfg.regime_min_gap)
        np.testing.assert_array_equal(law[0], [0.9, 0.12, 1.8, 0.55, 0.3])
        heading = _schedule(cfg, seed=seed)["heading"]
        assert set(np.flatnonzero(np.diff(heading)) + 1) <= set(changes)


def test_no_switches_keeps_one_regime_and_task_switches_move_targets_together():
    still = _schedule(V1.pointmass)
    assert np.all(still["law_gains"] == still["law_gains"][0]) and not still["heading"].any()
    moved = _schedule(dataclasses.replace(V2.pointmass, task_switch_prob=1.0), task="formation")["target_shift"]
    assert moved.any() and np.abs(moved).max() <= V2.pointmass.target_shift_max
    assert not _schedule(V2.pointmass, task="formation")["heading"].any()


def test_a_flocking_heading_switch_turns_the_task_vectors():
    cfg = PointMassConfig(steps=60, regime_switches=(1, 1), regime_min_gap=20, task_switch_prob=1.0)
    b = simulate(cfg, task="flocking", n_robots=8, graph="ring", n_episodes=3, rng=np.random.default_rng(2))
    q = b.task_vectors  # [E, T, N, 2], unit vectors of the active robots
    assert np.allclose(q[:, 0][b.active[:, 0]], [1.0, 0.0])
    turned = ~np.isclose(q[..., 0], 1.0) & b.active  # [E, T, N]
    assert turned.any(axis=(1, 2)).all()  # every episode's heading switched once
    norms = np.linalg.norm(q, axis=-1)[b.active]
    np.testing.assert_allclose(norms, 1.0, atol=1e-6)


def test_label_std_rule_and_v2_scales_come_from_the_paper_train_split(tmp_path):
    with pytest.raises(ValueError, match="constant"):
        label_std_scales(np.ones((5, 10)))
    from training.data import open_dataset
    from training.data.writer import write_dataset
    train_only = dataclasses.replace(paper(), splits=tuple(s for s in paper().splits if s.name == "train"))
    write_dataset(train_only, tmp_path / "data", progress=False)
    split = open_dataset(tmp_path / "data").split("train")
    labels = np.concatenate([np.asarray(split.load(i).labels) for i in range(len(split))])  # [E*T, 10]
    assert V2.quantity_scales == label_std_scales(labels)


def test_the_crazyflie_engine_reads_the_default_worlds_units():
    cfg = EngineConfig(n_robots=3, graph="ring", walls=False)
    assert cfg.v_ref == get_world(DEFAULT_WORLD).v_ref
    eng = SwarmEngine(cfg)
    try:
        eng.reset(0)
        v = np.array([0.6, 0.8])  # normalised, |v| = 1: the cruise speed of the point-mass law
        eng.apply(np.tile(v / cfg.model_dt, (3, 1)))
        for _ in range(15):
            eng.advance_model_step()
        pos = eng.record.positions  # [T, N, 2] normalised
        step = pos[-1] - pos[-2]  # [N, 2] one model step once the set-point is tracked
        np.testing.assert_allclose(step, np.tile(DT * cfg.v_ref * v, (3, 1)), rtol=0.1)
    finally:
        eng.close()


def test_the_committed_v1_cohort_continues_under_the_paper_v1_experiment_preset(tmp_path):
    # What COMMANDS.md says: copy stage0/ into a root, regenerate the data, rerun with --preset paper-v1.
    import shutil
    from pathlib import Path

    from swarm_common.cli import UsageError
    from training.label_efficiency import _check_settings, _infer_settings
    committed = Path(__file__).resolve().parents[1] / "results" / "replication"
    root = tmp_path / "replication"
    shutil.copytree(committed / "stage0", root / "stage0")
    (root / "data").mkdir()
    shutil.copy(committed / "data_manifest.json", root / "data" / "manifest.json")
    assert _infer_settings(root) == {"data_seed": 0, "preset": "paper-v1", "stage0_seed": 0,
                                     "stage0_preset": "paper-v1"}
    settings = {"experiment": "label-efficiency", "preset": "paper", "data_seed": 0, "stage0_seed": 0,
                "stage0_overrides": {}, "stage1_overrides": {}}
    with pytest.raises(UsageError, match="made with --preset paper-v1, not --preset paper"):
        _check_settings(root, settings, [0])
    _check_settings(root, {**settings, "preset": "paper-v1"}, [0])
