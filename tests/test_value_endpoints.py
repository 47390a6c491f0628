"""training.value.endpoints: value MSE, within-group score Pearson and regret on known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from physics_server.branches import PlanFamily, plan_costs
from training.value.endpoints import SCOPES, ValueRows, value_endpoints

# Three plans (S = 2) with distinct known costs: 0, 0.01 * 1 + 0.02 * 1 = 0.03, 0.01 * 0.5 + 0.02 = 0.025.
ALPHAS = np.array([[0.0, 0.0], [1.0, 1.0], [-1.0, 0.0]])  # [P, S]
COSTS = np.array([0.0, 0.03, 0.025])  # [P]


def _rows(s_true_by_group, s_hat_by_group, n_robots_by_group, shuffle_seed=None):
    """Rows whose true and predicted *scores* are given per group (utilities add the known costs)."""
    group, context, n_robots, plan, u_true, u_hat = [], [], [], [], [], []
    for g, (s_true, s_hat, n) in enumerate(zip(s_true_by_group, s_hat_by_group, n_robots_by_group)):
        for p in range(len(s_true)):
            group.append(10 * g + 3)  # ids need not be contiguous
            context.append(g // 2)
            n_robots.append(n)
            plan.append(p)
            u_true.append(s_true[p] + COSTS[p])
            u_hat.append(s_hat[p] + COSTS[p])
    order = np.arange(len(group))
    if shuffle_seed is not None:  # row order must not matter
        order = np.random.default_rng(shuffle_seed).permutation(order)
    plan = np.asarray(plan)
    return ValueRows(group=np.asarray(group)[order], context=np.asarray(context)[order],
                     n_robots=np.asarray(n_robots)[order], plan=plan[order], alphas=ALPHAS[plan][order],
                     u_true=np.asarray(u_true)[order], u_hat=np.asarray(u_hat)[order])


def test_costs_are_the_branches_costs():
    np.testing.assert_allclose(plan_costs(ALPHAS), COSTS)


def test_perfect_predictions():
    family = PlanFamily()
    alphas = family.alphas()  # [25, 4]
    rng = np.random.default_rng(0)
    n_groups = 6
    u = rng.normal(size=n_groups * family.n_plans)
    plan = np.tile(np.arange(family.n_plans), n_groups)
    group = np.repeat(np.arange(n_groups), family.n_plans)
    rows = ValueRows(group=group, context=group // 3, n_robots=np.repeat([8, 8, 8, 16, 16, 32], family.n_plans),
                     plan=plan, alphas=alphas[plan], u_true=u, u_hat=u.copy())
    out = value_endpoints(rows)
    assert list(out) == ["overall", "n8", "n16", "n32"]
    for scope in out.values():
        assert scope["mse"] == 0.0
        assert scope["pearson"] == pytest.approx(1.0)
        assert scope["regret"] == 0.0
        assert scope["pearson_undefined"] == 0
    assert (out["overall"]["rows"], out["overall"]["groups"]) == (150, 6)
    assert (out["n8"]["groups"], out["n16"]["groups"], out["n32"]["groups"]) == (3, 2, 1)


def test_hand_built_two_groups_three_plans():
    # Group A (N=8): s = (0, 1, 2), s_hat = (0, 2, 1): r = 1 / 2, picks plan 1, regret 2 - 1 = 1,
    #   u errors (0, 1, -1). Group B (N=16): s_hat = (0, 1, 3): r = 3 / sqrt(2 * 42 / 9) = 9 / sqrt(84),
    #   picks plan 2, regret 0, u errors (0, 0, 1).
    rows = _rows([(0, 1, 2), (0, 1, 2)], [(0, 2, 1), (0, 1, 3)], [8, 16], shuffle_seed=3)
    out = value_endpoints(rows)
    assert set(out) == {"overall", "n8", "n16"}  # no N=32 rows: that scope is left out
    r_b = 9 / math.sqrt(84)
    assert out["overall"]["mse"] == pytest.approx(3 / 6)
    assert out["overall"]["pearson"] == pytest.approx((0.5 + r_b) / 2)
    assert out["overall"]["regret"] == pytest.approx(0.5)
    assert (out["overall"]["rows"], out["overall"]["groups"]) == (6, 2)
    assert out["n8"]["mse"] == pytest.approx(2 / 3)
    assert out["n8"]["pearson"] == pytest.approx(0.5)
    assert out["n8"]["regret"] == pytest.approx(1.0)
    assert out["n16"]["mse"] == pytest.approx(1 / 3)
    assert out["n16"]["pearson"] == pytest.approx(r_b)
    assert out["n16"]["regret"] == pytest.approx(0.0, abs=1e-12)


def test_reversed_ranking():
    rows = _rows([(0, 1, 2)], [(2, 1, 0)], [8])
    out = value_endpoints(rows)["overall"]
    assert out["pearson"] == pytest.approx(-1.0)
    assert out["regret"] == pytest.approx(2.0)  # picks the worst plan


def test_constant_prediction_is_undefined_and_ties_pick_the_first_plan():
    rows = _rows([(0, 1, 2), (0, 1, 2)], [(5, 5, 5), (0, 1, 2)], [8, 8], shuffle_seed=1)
    out = value_endpoints(rows)["overall"]
    assert out["pearson_undefined"] == 1
    assert out["pearson"] == pytest.approx(1.0)  # the defined group only
    assert out["regret"] == pytest.approx((2.0 + 0.0) / 2)  # the tie picks plan 0 (s = 0)
    only = value_endpoints(_rows([(0, 1, 2)], [(5, 5, 5)], [8]))["overall"]
    assert only["pearson"] is None and only["pearson_undefined"] == 1


def test_scope_filtering():
    rows = _rows([(0, 1, 2), (0, 1, 2), (0, 1, 2)], [(0, 1, 2), (2, 1, 0), (0, 2, 1)], [8, 32, 32])
    out = value_endpoints(rows, {"small": 8, "large": 32, "missing": 64, "all": None})
    assert list(out) == ["small", "large", "all"]
    assert out["small"]["pearson"] == pytest.approx(1.0)
    assert out["large"]["pearson"] == pytest.approx((-1.0 + 0.5) / 2)
    assert out["large"]["groups"] == 2 and out["all"]["groups"] == 3
    assert SCOPES == {"overall": None, "n8": 8, "n16": 16, "n32": 32}
    with pytest.raises(ValueError, match="swarm size"):
        value_endpoints(rows, {"bad": "8"})


def test_rows_validation():
    rows = _rows([(0, 1, 2)], [(0, 1, 2)], [8])
    fields = {name: getattr(rows, name) for name in ("group", "context", "n_robots", "plan", "alphas", "u_true", "u_hat")}
    with pytest.raises(ValueError, match="non-finite"):
        ValueRows(**{**fields, "u_hat": np.array([0.0, np.nan, 1.0])})
    with pytest.raises(ValueError, match="shape"):
        ValueRows(**{**fields, "u_true": np.zeros(2)})
    with pytest.raises(ValueError, match="int"):
        ValueRows(**{**fields, "group": np.zeros(3)})
    with pytest.raises(ValueError, match="n_robots"):
        ValueRows(**{**fields, "n_robots": np.array([8, 8, 16])})
    with pytest.raises(ValueError, match="same plan twice"):
        ValueRows(**{**fields, "plan": np.array([0, 1, 1])})


def test_save_load_round_trip_and_corrupt_files(tmp_path):
    rows = _rows([(0, 1, 2), (0, 1, 2)], [(0, 2, 1), (0, 1, 3)], [8, 16], shuffle_seed=2)
    path = tmp_path / "rows.npz"
    rows.save(path)
    back = ValueRows.load(path)
    for name in ("group", "context", "n_robots", "plan", "alphas", "u_true", "u_hat"):
        np.testing.assert_array_equal(getattr(back, name), getattr(rows, name))
    assert value_endpoints(back) == value_endpoints(rows)

    bad = tmp_path / "bad.npz"
    for content in (b"not an archive at all", path.read_bytes()[: path.stat().st_size // 2]):
        bad.write_bytes(content)
        with pytest.raises(ValueError, match="not a ValueRows file") as info:
            ValueRows.load(bad)
        assert "\n" not in str(info.value) and str(bad) in str(info.value)
    np.savez(bad, group=rows.group)  # missing keys
    with pytest.raises(ValueError, match="expected") as info:
        ValueRows.load(bad)
    assert "\n" not in str(info.value)
    with pytest.raises(ValueError, match="not a ValueRows file"):
        ValueRows.load(tmp_path / "absent.npz")
