"""Objectives (paper eqs. 5-7), stage-0 mean target, EMA and collapse metrics on small tensors."""
from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from training.collapse import collapse_metrics, ema_update, variance_hinge
from training.objectives import (
    ObjectiveConfig,
    agreement_loss,
    anchor_loss,
    collective_state_loss,
    future_recon_loss,
    mean_target_loss,
    stage1_loss,
)


def _case():
    """B=2, N=2, H=2 with receiver (1, 1) inactive at t."""
    z_hat = torch.zeros(2, 2, 2, 17, 65)
    z_target = torch.zeros(2, 2, 17, 65)
    z_hat[0, 0, 0, 0, 0] = 2.0  # error 4
    z_hat[0, 1, 1, 3, 7] = 1.0  # error 1
    z_hat[1, 0, 0] = 1.0  # error 1105
    z_hat[1, 1] = 100.0  # inactive: must not count
    active_t = torch.tensor([[True, True], [True, False]])
    return z_hat, z_target, active_t


def test_collective_state_loss_hand_computed():
    z_hat, z_target, active_t = _case()
    # M_Z = |H| * sum_b |V_t^b| = 2 * 3 = 6, D_Z = 1105
    expected = (4.0 + 1.0 + 1105.0) / (6 * 1105)
    assert math.isclose(float(collective_state_loss(z_hat, z_target, active_t)), expected, rel_tol=1e-6)
    empty = torch.zeros(2, 2, dtype=torch.bool)
    assert float(collective_state_loss(z_hat, z_target, empty)) == 0.0  # M_Z = max(1, 0)


def test_target_is_stop_gradient():
    z_hat, z_target, active_t = _case()
    z_hat.requires_grad_(True)
    z_target.requires_grad_(True)
    collective_state_loss(z_hat, z_target, active_t).backward()
    assert z_target.grad is None
    assert z_hat.grad[1, 1].abs().sum() == 0  # inactive receiver gets no gradient
    assert math.isclose(float(z_hat.grad[0, 0, 0, 0, 0]), 2 * 2.0 / (6 * 1105), rel_tol=1e-6)


def test_future_recon_loss_hand_computed():
    r_hat = torch.zeros(1, 3, 2, 17, 7)
    r_target = torch.ones(1, 2, 17, 7)
    active_t = torch.tensor([[True, False, True]])
    # every active (i, h) has error 119; M_Z = 2 * 2 = 4, D_R = 119 -> 4 * 119 / (4 * 119) = 1
    assert math.isclose(float(future_recon_loss(r_hat, r_target, active_t)), 1.0, rel_tol=1e-6)


def test_anchor_loss_masks_and_normalisation():
    e_hat = torch.zeros(1, 2, 2, 64)
    e_future = torch.zeros(1, 2, 2, 64)
    e_future[0, 0, 0, :] = 1.0  # error 64, in Q
    e_future[0, 0, 1, :2] = 3.0  # error 18, robot inactive at t+4 -> not in Q
    e_future[0, 1, :, :] = 5.0  # robot inactive at t -> not in Q
    active_t = torch.tensor([[True, False]])
    active_future = torch.tensor([[[True, False], [True, True]]])
    # Q = {(0, 0, h=2)} -> M_e = 1, D_e = 64
    assert math.isclose(float(anchor_loss(e_hat, e_future, active_t, active_future)), 1.0, rel_tol=1e-6)
    none = torch.zeros(1, 2, 2, dtype=torch.bool)
    assert float(anchor_loss(e_hat, e_future, active_t, none)) == 0.0


def test_stage1_loss_combines_with_lambda_two_and_zero_agreement():
    assert ObjectiveConfig().anchor_weight == 2.0 and ObjectiveConfig().agreement_weight == 0.0
    z_hat, z_target, active_t = _case()
    e_hat, e_future = torch.zeros(2, 2, 2, 64), torch.ones(2, 2, 2, 64)
    active_future = torch.ones(2, 2, 2, dtype=torch.bool)
    out = stage1_loss("cs-jepa", z_hat=z_hat, target=z_target, e_hat=e_hat, e_future=e_future,
                      active_t=active_t, active_future=active_future)
    assert math.isclose(float(out["anchor"]), 1.0, rel_tol=1e-6)
    assert math.isclose(float(out["total"]), float(out["target"]) + 2.0, rel_tol=1e-6)
    assert float(out["agreement"]) == 0.0
    r_hat, r_target = torch.zeros(2, 2, 2, 17, 7), torch.zeros(2, 2, 17, 7)
    out_fr = stage1_loss("future-recon", z_hat=z_hat, target=r_target, r_hat=r_hat, e_hat=e_hat,
                         e_future=e_future, active_t=active_t, active_future=active_future)
    assert math.isclose(float(out_fr["total"]), 2.0, rel_tol=1e-6)
    with pytest.raises(ValueError):
        stage1_loss("future-recon", z_hat=z_hat, target=r_target, e_hat=e_hat, e_future=e_future,
                    active_t=active_t, active_future=active_future)
    with pytest.raises(ValueError, match=r"unknown ObjectiveConfig key\(s\): lambda "):
        ObjectiveConfig.from_dict({"lambda": 2})
    with_agreement = stage1_loss("cs-jepa", z_hat=z_hat, target=z_target, e_hat=e_hat, e_future=e_future,
                                 active_t=active_t, active_future=active_future,
                                 cfg=ObjectiveConfig(agreement_weight=1.0))
    assert float(with_agreement["agreement"]) > 0


def test_agreement_loss_zero_for_identical_receivers():
    z = torch.randn(1, 1, 2, 17, 65).expand(2, 3, 2, 17, 65).clone()
    active = torch.ones(2, 3, dtype=torch.bool)
    assert float(agreement_loss(z, active)) < 1e-10
    z[0, 2] = float("nan")
    active[0, 2] = False  # inactive receivers are ignored even if garbage
    assert float(agreement_loss(z, active)) < 1e-10


def test_mean_target_loss_hand_computed():
    pred = torch.zeros(1, 2, 2, 64)
    target_emb = torch.zeros(1, 2, 2, 64)
    target_emb[0, 0, :, :] = 2.0
    target_emb[0, 1, 0, :] = 4.0  # robot 1 active only at t+2
    active_t = torch.tensor([[True, True]])
    active_future = torch.tensor([[[True, True], [True, False]]])
    # targets: t+2 mean = 3, t+4 mean = 2 -> per receiver error 64*9 + 64*4; 2 receivers; M = 4, D = 64
    expected = 2 * (64 * 9 + 64 * 4) / (4 * 64)
    assert math.isclose(float(mean_target_loss(pred, target_emb, active_t, active_future)), expected, rel_tol=1e-6)


def test_ema_update_and_collapse_metrics():
    online, target = nn.Linear(3, 2), nn.Linear(3, 2)
    with torch.no_grad():
        online.weight.fill_(1.0), online.bias.fill_(1.0), target.weight.fill_(0.0), target.bias.fill_(0.0)
    ema_update(target, online, decay=0.75)
    assert torch.allclose(target.weight, torch.full((2, 3), 0.25))
    with pytest.raises(ValueError):
        ema_update(target, online, decay=1.5)
    g = torch.Generator().manual_seed(0)
    spread = torch.randn(512, 16, generator=g)
    collapsed = torch.ones(512, 16) + 1e-9 * torch.randn(512, 16, generator=g)
    healthy, dead = collapse_metrics(spread), collapse_metrics(collapsed)
    assert healthy["effective_rank"] > 14 and abs(healthy["std_mean"] - 1.0) < 0.1
    assert dead["std_mean"] < 1e-6
    rank_one = torch.randn(512, 1, generator=g) * torch.randn(1, 16, generator=g)
    assert collapse_metrics(rank_one)["effective_rank"] < 1.01
    assert float(variance_hinge(collapsed, floor=1.0)) > 0.95
    assert float(variance_hinge(spread * 3.0, floor=1.0)) == 0.0
