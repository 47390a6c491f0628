"""Registries tested over every entry (tasks, graphs, fault presets).

Each test iterates the registry itself (``TASKS``, ``GRAPHS``, ``FAULT_PRESETS``), so a newly
registered entry is covered automatically; where the expected values come from the docs
(docs/world.md, docs/runtime.md) a table keyed by name must cover exactly the registry.
"""

import json
from dataclasses import asdict

import numpy as np
import pytest

from physics_server.collective import QUANTITY_INDEX, QUANTITY_NAMES, utility
from physics_server.graphs import (GRAPHS, MAX_DEGREE, GraphKind, get_graph, graph_adjacency,
                                   restrict_to_active)
from physics_server.pointmass import EpisodeBatch, PointMassConfig, simulate
from physics_server.tasks import TASK_NAMES, TASKS, get_task
from swarm_runtime.config import FAULT_PRESETS, FaultConfig, RunConfig
from swarm_runtime.faults import FaultModel

# --------------------------------------------------------------------------------------------
# Tasks
# --------------------------------------------------------------------------------------------

TINY = PointMassConfig(steps=8)
N_ROBOTS, N_EPISODES = 6, 2  # small_world needs N >= 5; floor(0.3 * 6) = 1 robot may drop out

DOC_TASK_GAIN_RANGES = {"flocking": (0.0, 0.5), "formation": (0.3, 1.2), "coverage": (0.3, 1.2)}
"""docs/world.md, Tasks table: task gain range per task."""

DOC_QUANTITY_RANGES = {  # docs/world.md, collective quantities table (closed bounds)
    "polarization": (0, 1), "target_alignment": (0, 1), "cohesion": (0, 1),
    "dispersion": (0, 0.71), "angular_momentum": (0, 1), "connectivity": (0, 1),
    "cluster_count": (0, 1), "collision_fraction": (0, 1), "mean_speed": (0, 1),
    "task_score": (0, 1),
}
UTILITY_RANGE = (-2.5, 1.0)  # task_score - 0.5 (1 - connectivity) - 2 collision_fraction
TOL = 1e-5  # float32 labels


def _episodes(task, graph, seed, cfg=TINY):
    return simulate(cfg, task=task, n_robots=N_ROBOTS, graph=graph, n_episodes=N_EPISODES,
                    rng=np.random.default_rng(seed))


def test_task_registry_names_and_documented_table_agree():
    assert TASK_NAMES == tuple(TASKS)
    assert set(DOC_TASK_GAIN_RANGES) == set(TASKS), (
        "a registered task needs its row in docs/world.md (Tasks table) and in DOC_TASK_GAIN_RANGES here; "
        f"registry only: {sorted(set(TASKS) - set(DOC_TASK_GAIN_RANGES))}, "
        f"table only: {sorted(set(DOC_TASK_GAIN_RANGES) - set(TASKS))}")
    assert set(DOC_QUANTITY_RANGES) == set(QUANTITY_NAMES)


@pytest.mark.parametrize("name", list(TASKS))
def test_task_entry_protocol(name):
    task = TASKS[name]
    assert task.name == name and get_task(name) is task
    assert tuple(task.task_gain_range) == DOC_TASK_GAIN_RANGES[name]
    rng = np.random.default_rng(11)
    start = rng.uniform(0.2, 0.8, size=(N_ROBOTS, 2))
    targets = task.assign_targets(start, np.random.default_rng(3))
    assert targets.shape == (N_ROBOTS, 2)
    if task.has_targets:
        assert np.isfinite(targets).all() and np.all((targets >= 0) & (targets <= 1))
        np.testing.assert_array_equal(targets, task.assign_targets(start, np.random.default_rng(3)))
    else:
        assert np.isnan(targets).all()
    pos = rng.uniform(size=(5, N_ROBOTS, 2))
    q = task.task_vectors(pos, targets)
    assert q.shape == pos.shape and np.isfinite(q).all()
    vel = rng.normal(0.0, 1.5, size=pos.shape)
    weight = rng.uniform(size=(5, N_ROBOTS)) > 0.3
    score = task.score(vel, q, weight)
    assert score.shape == (5,) and np.all((score >= 0) & (score <= 1))


@pytest.mark.parametrize("name", [name for name, task in TASKS.items() if not task.has_targets])
def test_target_free_task_vectors_do_not_depend_on_position(name):
    """The point-mass simulator evaluates a target-free task's vectors once per episode
    (physics_server/pointmass.py, ``constant_q``), so they must not depend on position."""
    task, rng = TASKS[name], np.random.default_rng(12)
    targets = task.assign_targets(rng.uniform(size=(N_ROBOTS, 2)), rng)
    first = task.task_vectors(rng.uniform(size=(3, N_ROBOTS, 2)), targets)
    second = task.task_vectors(rng.uniform(size=(3, N_ROBOTS, 2)), targets)
    np.testing.assert_array_equal(first, second, err_msg=(
        f"task {name!r} has no targets but position-dependent task vectors: give it targets "
        "(has_targets=True) or extend the simulator's constant_q shortcut"))


@pytest.mark.parametrize("graph", list(GRAPHS))
@pytest.mark.parametrize("task", list(TASKS))
def test_task_episode_contract_and_ranges(task, graph):
    b = _episodes(task, graph, seed=5)
    e, t, n = N_EPISODES, TINY.steps, N_ROBOTS
    shapes = {"positions": (e, t, n, 2), "velocities": (e, t, n, 2), "task_vectors": (e, t, n, 2),
              "active": (e, t, n), "adjacency": (e, t, n, n), "targets": (e, n, 2),
              "labels": (e, t, len(QUANTITY_NAMES)), "gains": (e, 4)}
    assert set(shapes) == set(EpisodeBatch.__dataclass_fields__)
    for field, shape in shapes.items():
        arr = getattr(b, field)
        assert arr.shape == shape, field
        assert arr.dtype == (np.bool_ if field in ("active", "adjacency") else np.float32), field
        if field != "targets":
            assert np.isfinite(arr).all(), field
    has_targets = get_task(task).has_targets
    assert (np.isfinite(b.targets).all() if has_targets else np.isnan(b.targets).all())
    assert np.isfinite(b.observations()).all()
    assert np.all((b.positions >= 0) & (b.positions <= 1))
    for name, (lo, hi) in DOC_QUANTITY_RANGES.items():
        col = b.labels[..., QUANTITY_INDEX[name]]
        assert np.all((col >= lo - TOL) & (col <= hi + TOL)), name
    # task_score is the registered task's own score of the frame (over the active robots)
    np.testing.assert_allclose(
        b.labels[..., QUANTITY_INDEX["task_score"]],
        get_task(task).score(b.velocities.astype(np.float64), b.task_vectors.astype(np.float64),
                             b.active), atol=1e-5)
    u = utility(b.labels)
    assert u.shape == (e, t) and np.all((u >= UTILITY_RANGE[0] - TOL) & (u <= UTILITY_RANGE[1] + TOL))


@pytest.mark.parametrize("task", list(TASKS))
def test_task_episodes_are_seeded(task):
    graph = next(iter(GRAPHS))
    a, b, c = _episodes(task, graph, 7), _episodes(task, graph, 7), _episodes(task, graph, 8)
    for field in EpisodeBatch.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert not np.array_equal(a.positions, c.positions)
    assert not np.array_equal(a.labels, c.labels)


# --------------------------------------------------------------------------------------------
# Graphs (tests/test_graphs.py covers degree bounds / symmetry with every robot active and the
# per-graph structure; here: registry consistency, inactive robots for every graph, and the
# graph an episode actually records)
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", list(GRAPHS))
def test_graph_entry_is_consistent(name):
    kind = GRAPHS[name]
    assert isinstance(kind, GraphKind) and kind.name == name and get_graph(name) is kind
    if kind.dynamic:
        assert callable(kind.from_positions) and kind.build is None
    else:
        assert callable(kind.build) and kind.from_positions is None


@pytest.mark.parametrize("name", list(GRAPHS))
def test_every_graph_ignores_inactive_robots_and_is_seeded(name):
    n = 14
    rng = np.random.default_rng(2)
    pos = rng.uniform(size=(n, 2))
    active = np.ones(n, dtype=bool)
    active[[1, 6, 7]] = False
    adj = graph_adjacency(name, pos, active, np.random.default_rng(9))
    assert adj.shape == (n, n) and adj.dtype == bool
    assert np.array_equal(adj, adj.T) and not np.diagonal(adj).any()
    assert not adj[~active].any() and not adj[:, ~active].any()
    assert adj.sum(axis=1).max() <= MAX_DEGREE and adj.any()
    np.testing.assert_array_equal(adj, graph_adjacency(name, pos, active, np.random.default_rng(9)))


@pytest.mark.parametrize("name", list(GRAPHS))
def test_episode_adjacency_is_the_registered_graph(name):
    cfg = PointMassConfig(steps=12, dropout_episode_prob=1.0, rejoin_prob=1.0)
    b = simulate(cfg, task=next(iter(TASKS)), n_robots=10, graph=name, n_episodes=2,
                 rng=np.random.default_rng(4))
    kind = GRAPHS[name]
    pair_active = b.active[..., :, None] & b.active[..., None, :]  # [E, T, N, N]
    assert (~b.active).any()  # dropouts happen, so the restriction is exercised
    if kind.dynamic:  # recomputed every frame from the recorded positions
        expected = kind.from_positions(b.positions.astype(np.float64), b.active)
        hint = ("the point-mass simulator recomputes dynamic graphs itself (physics_server/pointmass.py, "
                "mutual kNN only): a new dynamic graph needs its branch there too")
    else:  # one fixed graph per episode, restricted to the active robots of each frame
        expected = b.adjacency.any(axis=1, keepdims=True) & pair_active
        hint = "a fixed graph must hold for the whole episode, restricted to the active robots"
    np.testing.assert_array_equal(b.adjacency, expected, err_msg=f"graph {name!r}: {hint}")


# --------------------------------------------------------------------------------------------
# Fault presets
# --------------------------------------------------------------------------------------------

DOC_PRESETS = {
    # docs/runtime.md "Faults": clean; loss = Bernoulli 0.2; delay = 1 step + jitter (0.5 chance
    # of one more step); combined = loss + delay + jitter + async updates (skip 0.05)
    "clean": dict(loss=0.0, delay=0, jitter=0.0, async_updates=False, skip=0.0),
    "loss": dict(loss=0.2, delay=0, jitter=0.0, async_updates=False, skip=0.0),
    "delay": dict(loss=0.0, delay=1, jitter=0.5, async_updates=False, skip=0.0),
    "combined": dict(loss=0.2, delay=1, jitter=0.5, async_updates=True, skip=0.05),
}
F_STEPS, F_ROBOTS, F_TICKS = 300, 12, 4  # 132 directed links x 300 steps = 39,600 messages
SKIP_ROBOTS = 200  # 60,000 robot-steps for the skip rate


def _link_arrays(fm):
    """delivered [L, S] bool and extra delay [L, S] (release - s - same-period order term)."""
    steps = np.arange(F_STEPS)
    delivered, delay = [], []
    for src in range(F_ROBOTS):
        for dst in range(F_ROBOTS):
            if src == dst:
                continue
            sched = fm.link(src, dst)
            order = 1 if fm.phase(src) >= fm.phase(dst) else 0
            delivered.append(sched.delivered)
            delay.append(sched.release - steps - order)
            assert all(fm.delivered(src, dst, s) == bool(sched.delivered[s]) for s in (0, 17))
            assert fm.release(src, dst, 17) == int(sched.release[17])
    return np.array(delivered), np.array(delay)


def test_fault_preset_table_covers_the_registry():
    assert set(DOC_PRESETS) == set(FAULT_PRESETS), (
        "a registered fault preset needs its row in docs/runtime.md (Faults) and in DOC_PRESETS here; "
        f"registry only: {sorted(set(FAULT_PRESETS) - set(DOC_PRESETS))}, "
        f"table only: {sorted(set(DOC_PRESETS) - set(FAULT_PRESETS))}")


@pytest.mark.parametrize("name", FAULT_PRESETS)
def test_fault_preset_builds_and_round_trips(name):
    fault = FaultConfig.preset(name)
    assert isinstance(fault, FaultConfig)
    assert FaultConfig.from_dict(asdict(fault)) == fault
    run = RunConfig(robots=5, faults=name, fault=fault, seed=3)
    d = run.to_dict()
    back = RunConfig.from_dict(d)
    assert back == run and back.fault == fault and isinstance(back.fault, FaultConfig)
    via_json = RunConfig.from_dict(json.loads(json.dumps(d)))  # to_dict is JSON-ready
    assert via_json == run and via_json.to_dict() == d


@pytest.mark.parametrize("name", FAULT_PRESETS)
def test_fault_preset_behaviour_matches_the_docs(name):
    doc = DOC_PRESETS[name]
    fm = FaultModel(FaultConfig.preset(name), seed=5, episode=1, steps=F_STEPS,
                    ticks_per_step=F_TICKS)
    delivered, delay = _link_arrays(fm)
    loss_rate = 1.0 - delivered.mean()
    if doc["loss"] == 0.0:
        assert delivered.all()
    else:  # binomial std ~0.002 here; a 10 % or 30 % rate (or 18 % / 22 %) fails
        assert abs(loss_rate - doc["loss"]) < 0.015, loss_rate
    # every message is delayed by the fixed delay, plus at most one jitter step
    assert delay.min() == doc["delay"]
    extra = delay - doc["delay"]
    assert set(np.unique(extra).tolist()) <= {0, 1}
    if doc["jitter"] == 0.0:
        assert not extra.any()
    else:
        assert abs(extra.mean() - doc["jitter"]) < 0.02, extra.mean()
    if name == "clean":  # h(t-1) at t: release exactly one step later, nothing dropped or skipped
        assert all(fm.release(0, 1, s) == s + 1 for s in range(F_STEPS))
    if name == "delay":
        assert delay.min() >= 1
    phases = np.array([fm.phase(i) for i in range(SKIP_ROBOTS)])
    skips = np.array([[fm.skips(i, s) for s in range(F_STEPS)] for i in range(SKIP_ROBOTS)])
    assert np.all((phases >= 0) & (phases < F_TICKS))
    if doc["async_updates"]:
        assert len(np.unique(phases)) == F_TICKS  # every robot draws its own phase
        assert abs(skips.mean() - doc["skip"]) < 0.01, skips.mean()  # std ~0.001
    else:
        assert not phases.any() and not skips.any()


def test_run_config_accepts_exactly_the_registered_tasks_and_graphs():
    for task in TASKS:
        for graph in GRAPHS:
            RunConfig(robots=6, task=task, graph=graph)
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        RunConfig(robots=6, task="nope")
    with pytest.raises(ValueError, match="unknown graph 'nope'"):
        RunConfig(robots=6, graph="nope")
