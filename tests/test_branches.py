"""Counterfactual branches of the point-mass world (physics_server.branches.simulate_branches)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from physics_server.branches import (LAW_GAIN_NAMES, Branches, PlanFamily, PlanGrid, family_from_dict, plan_costs,
                                     plan_law_multipliers, plan_scores, simulate_branches)
from physics_server.collective import QUANTITY_INDEX, R_COLLIDE, collective_state, utility
from physics_server.flocking import FlockingGains
from physics_server.pointmass import advance, draw_rows, run_rows, simulate
from physics_server.tasks.formation import D_TASK
from physics_server.worlds import get_world

CFG = dataclasses.replace(get_world("v2").pointmass, steps=40)
FAMILY = PlanFamily()
CONTEXTS = [15, 24, 35]  # the first and the last frame that fit 40 frames, 4-step plans
FRAME_FIELDS = ("positions", "velocities", "task_vectors", "active", "adjacency", "labels")


def _branches(task="flocking", graph="small_world", n=8, seed=3, family=FAMILY, contexts=CONTEXTS):
    return simulate_branches(CFG, task=task, n_robots=n, graph=graph, rng=np.random.default_rng(seed),
                             context_frames=contexts, family=family)


@pytest.mark.parametrize("graph", ["small_world", "ring", "mutual_knn"])
@pytest.mark.parametrize("task", ["flocking", "formation", "coverage"])
def test_the_zero_plan_branch_is_the_episode_itself(task, graph):
    base, branches = _branches(task, graph)
    plain = simulate(CFG, task=task, n_robots=8, graph=graph, n_episodes=1, rng=np.random.default_rng(3))
    for f in dataclasses.fields(plain):  # the base episode is exactly simulate()'s
        assert np.array_equal(getattr(base, f.name), getattr(plain, f.name), equal_nan=True), f.name
    zero = FAMILY.zero_plan
    for c, t_c in enumerate(branches.context_frames):
        for name in FRAME_FIELDS:
            got, want = getattr(branches, name)[c, zero], getattr(base, name)[0, t_c + 1:t_c + 1 + FAMILY.horizon]
            assert got.dtype == want.dtype and np.array_equal(got, want), (name, int(t_c))  # bitwise


def test_branches_have_the_documented_shapes_and_scores():
    _, b = _branches(n=6)
    c, p, s, n = len(CONTEXTS), FAMILY.n_plans, FAMILY.horizon, 6
    expected = {"context_frames": ("int64", (c,)), "alphas": ("float64", (p, s)),
                "positions": ("float32", (c, p, s, n, 2)), "velocities": ("float32", (c, p, s, n, 2)),
                "task_vectors": ("float32", (c, p, s, n, 2)), "active": ("bool", (c, p, s, n)),
                "adjacency": ("bool", (c, p, s, n, n)), "labels": ("float32", (c, p, s, 10)),
                "utility": ("float64", (c, p)), "score": ("float64", (c, p))}
    assert {f.name for f in dataclasses.fields(Branches)} == set(expected)
    for name, (dtype, shape) in expected.items():
        value = getattr(b, name)
        assert (str(value.dtype), value.shape) == (dtype, shape), name
    assert np.array_equal(b.context_frames, CONTEXTS) and np.array_equal(b.alphas, FAMILY.alphas())
    assert np.array_equal(b.utility, utility(b.labels[:, :, -1].astype(np.float64)))
    assert np.array_equal(b.score, plan_scores(b.utility, b.alphas))


def test_branches_of_a_context_differ_only_by_their_plan():
    # Plans (0, 0, 0, 0) and (0, 0, 1, 1) share their first two steps: with common random numbers
    # their first two frames are bitwise equal, and they part only once the plans do.
    family = PlanFamily(levels=(0.0, 1.0))
    alphas = family.alphas()
    same_start = [int(np.flatnonzero((alphas == a).all(axis=1))[0]) for a in ([0, 0, 0, 0], [0, 0, 1, 1])]
    parted = 0
    for task in ("flocking", "formation"):
        _, b = _branches(task=task, family=family)
        first, second = (b.positions[:, k] for k in same_start)  # [C, S, N, 2]
        assert np.array_equal(first[:, :2], second[:, :2])
        assert np.array_equal(b.velocities[:, same_start[0], :2], b.velocities[:, same_start[1], :2])
        parted += int(not np.array_equal(first[:, 2:], second[:, 2:]))
        assert np.array_equal(b.active[:, 0], b.active[:, 1]) and np.array_equal(b.task_vectors[:, 0, 0],
                                                                                   b.task_vectors[:, 1, 0])
    assert parted > 0


def test_rows_of_one_episode_run_with_one_law_are_identical():
    # The same draws and the same law schedule in every row: every row is the same run.
    rows = draw_rows(CFG, task="coverage", n_robots=7, graph="mutual_knn", rngs=[np.random.default_rng(1)])
    first = run_rows(rows, rows.initial_state(), 0, CFG.steps, rows.law_schedule, snapshot_frames=(20,))
    copies = rows.repeat(0, 5)
    start = np.ascontiguousarray(np.repeat(first.snapshots[20], 5, axis=1))
    again = run_rows(copies, start, 20, CFG.steps, copies.law_schedule)
    assert np.array_equal(again.state, np.repeat(first.state[:, 20:], 5, axis=0))
    assert np.array_equal(again.adjacency, np.repeat(first.adjacency[:, 20:], 5, axis=0))


@pytest.mark.parametrize("frames", [[14], [15, 36], [], [[15]], [15.0]])
def test_context_frames_that_do_not_fit_are_one_line(frames):
    with pytest.raises(ValueError) as err:
        _branches(contexts=frames)
    assert "\n" not in str(err.value) and "context" in str(err.value)


def _two_robots(distance: float) -> np.ndarray:
    """Collective state [10] of two formation robots `distance` apart, each half of D_TASK from
    its slot, moving apart from each other."""
    pos = np.array([[0.4, 0.5], [0.4 + distance, 0.5]])
    vel = np.array([[-0.3, 0.0], [0.3, 0.0]])
    q = np.array([[D_TASK / 2, 0.0], [0.0, D_TASK / 2]])
    return collective_state(pos, vel, np.ones(2, dtype=bool), q, "formation").astype(np.float64)


@pytest.mark.parametrize("distance, connectivity, collisions", [
    (0.5 * R_COLLIDE, 1.0, 1.0),  # in contact: one component, both robots colliding
    (0.1, 1.0, 0.0),              # connected (< R_PROX), no contact
    (0.5, 0.5, 0.0),              # two components of one robot each
])
def test_utility_and_score_of_a_hand_placed_pair(distance, connectivity, collisions):
    labels = _two_robots(distance)
    assert labels[QUANTITY_INDEX["task_score"]] == pytest.approx(0.5)
    assert labels[QUANTITY_INDEX["connectivity"]] == connectivity
    assert labels[QUANTITY_INDEX["collision_fraction"]] == collisions
    u = 0.5 - 0.5 * (1.0 - connectivity) - 2.0 * collisions
    assert utility(labels) == pytest.approx(u, abs=1e-6)
    alphas = np.array([[0.0, 0.0, 0.0, 0.0], [1.0, 1.0, -0.5, -0.5], [-1.0, 0.0, 0.0, 0.0]])
    effort = np.mean(alphas ** 2, axis=1)  # [P]
    want = u - 0.01 * effort - 0.02 * np.abs(alphas[:, 0])  # [0, 0.00625 + 0.02, 0.0025 + 0.02] off u
    got = plan_scores(np.full(3, utility(labels)), alphas)
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert got[0] == utility(labels)  # the zero plan costs nothing


# ----- the closed-loop grid (PlanGrid): 25 (cohesion, cruise) plans held for 8 steps -----
GRID = PlanGrid()
GRID_CONTEXTS = [15, 23, 31]  # the first and the last frame that fit 40 frames, 8-step plans


@pytest.mark.parametrize("task, graph", [("flocking", "small_world"), ("formation", "mutual_knn"),
                                         ("coverage", "ring")])
def test_the_grid_zero_plan_branch_is_the_episode_itself(task, graph):
    base, b = _branches(task, graph, family=GRID, contexts=GRID_CONTEXTS)
    assert b.alphas.shape == (25, 8, 2) and np.array_equal(b.alphas, GRID.alphas())
    assert b.positions.shape == (3, 25, 8, 8, 2) and b.utility.shape == (3, 25)
    zero = GRID.zero_plan
    for c, t_c in enumerate(b.context_frames):
        for name in FRAME_FIELDS:
            got, want = getattr(b, name)[c, zero], getattr(base, name)[0, t_c + 1:t_c + 9]
            assert got.dtype == want.dtype and np.array_equal(got, want), (name, int(t_c))  # bitwise
    assert np.array_equal(b.score, b.utility - GRID.costs())


def test_a_grid_branch_depends_on_its_own_plan_and_the_episode_draws_only():
    # Common random numbers: plan (1, 0) of a 2 x 1 grid and of the full grid run with the same
    # noise, kicks and drop-outs, so their branches are bitwise equal whatever else is in the batch.
    small = PlanGrid(cohesion_levels=(0.0, 1.0), cruise_levels=(0.0,))
    _, full = _branches("formation", family=GRID, contexts=GRID_CONTEXTS)
    _, part = _branches("formation", family=small, contexts=GRID_CONTEXTS)
    k_full = int(np.flatnonzero((GRID.levels() == [1.0, 0.0]).all(axis=1))[0])
    for name in FRAME_FIELDS:
        assert np.array_equal(getattr(full, name)[:, k_full], getattr(part, name)[:, 1]), name
    assert (full.active == full.active[:, :1]).all()  # every plan sees the episode's drop-outs
    assert not np.array_equal(full.positions[:, k_full], full.positions[:, GRID.zero_plan])


def test_a_grid_plan_multiplies_cohesion_and_cruise_in_the_law_it_runs():
    multipliers = GRID.law_multipliers()  # [P, S, 5]
    cohesion, cruise = LAW_GAIN_NAMES.index("cohesion"), LAW_GAIN_NAMES.index("cruise")
    levels = GRID.levels()
    np.testing.assert_array_equal(multipliers[..., cohesion], np.exp2(levels[:, None, 0]).repeat(8, axis=1))
    np.testing.assert_array_equal(multipliers[..., cruise], np.exp2(levels[:, None, 1]).repeat(8, axis=1))
    assert (np.delete(multipliers, [cohesion, cruise], axis=-1) == 1.0).all()
    # One branch step against pointmass.advance with the episode's gains at t_c times the plan's.
    n, t_c, seed = 8, 23, 3
    base, b = _branches("flocking", n=n, seed=seed, family=GRID, contexts=[t_c])
    rows = draw_rows(CFG, task="flocking", n_robots=n, graph="small_world", rngs=[np.random.default_rng(seed)])
    state = run_rows(rows, rows.initial_state(), 0, t_c + 1, rows.law_schedule,
                     snapshot_frames=(t_c,)).snapshots[t_c]  # [4, 1, N] float64
    episode_gains = FlockingGains(*(float(g) for g in rows.law_schedule[t_c, :, 0, 0]))

    def one_step(plan: int) -> np.ndarray:
        _, vel = advance(state[:2].transpose(1, 2, 0), state[2:].transpose(1, 2, 0),
                         base.task_vectors[:, t_c].astype(np.float64), rows.active[:, t_c],
                         rows.active[:, t_c + 1], rows.static_adjacency(slice(t_c, t_c + 1))[:, 0],
                         GRID.gains(plan, nominal=episode_gains), rows.impulse[:, t_c], CFG.dt, CFG.n_avoid,
                         CFG.v_ref)
        return vel[0]  # [N, 2]

    strong, swapped = (int(np.flatnonzero((levels == pair).all(axis=1))[0]) for pair in ([1.0, -1.0], [-1.0, 1.0]))
    for plan in range(GRID.n_plans):
        np.testing.assert_allclose(b.velocities[0, plan, 0], one_step(plan), atol=1e-6)
    assert np.abs(b.velocities[0, strong, 0] - one_step(swapped)).max() > 1e-3  # the axes are not interchangeable


def test_grid_costs_on_known_alphas():
    s = 4
    alphas = np.array([np.zeros((s, 2)), np.tile([1.0, -0.5], (s, 1)),
                       np.r_[[[1.0, 0.0]], np.zeros((s - 1, 2))]])  # [P, S, 2]
    want = np.array([0.0, 0.01 * 1.25 + 0.02 * 1.5, 0.01 * 0.25 + 0.02])
    np.testing.assert_allclose(plan_costs(alphas), want, rtol=1e-12)
    np.testing.assert_allclose(plan_costs(np.stack([alphas, alphas])), [want, want], rtol=1e-12)  # [..., P, S, A]
    np.testing.assert_allclose(plan_scores(np.full((3, 3), 0.5), alphas), 0.5 - np.tile(want, (3, 1)), rtol=1e-12)
    np.testing.assert_allclose(GRID.costs()[GRID.zero_plan], 0.0)
    sequence = FAMILY.alphas()  # [P, S]: one axis, exactly the sequence cost
    assert np.array_equal(plan_costs(sequence[..., None][None]), plan_costs(sequence)[None])
    assert np.array_equal(FAMILY.costs(), 0.01 * np.mean(sequence ** 2, axis=1) + 0.02 * np.abs(sequence[:, 0]))
    assert np.array_equal(FAMILY.law_multipliers(), plan_law_multipliers(sequence))


def test_families_round_trip_by_kind():
    for family in (FAMILY, PlanFamily(levels=(0.0, 1.0), n_segments=3), GRID, PlanGrid(hold_steps=4)):
        data = family.to_dict()
        assert data["kind"] == family.KIND and family_from_dict(data) == family
        assert type(family).from_dict(data) == family
    assert family_from_dict({"levels": [0.0, 1.0]}) == PlanFamily(levels=(0.0, 1.0))  # no kind: a sequence
    for bad in ({"kind": "grid", "levels": [0.0]}, {"kind": "tree"}):
        with pytest.raises(ValueError):
            family_from_dict(bad)
    with pytest.raises(ValueError, match="not a sequence"):
        PlanFamily.from_dict(GRID.to_dict())
