"""Set tokenizer (paper eq. 4) and raw field, against hand-computed values."""
from __future__ import annotations

import math

import torch

from training.tokenizer import SIGMA, anchor_positions, raw_field, tokenize


def _weight(p, a) -> float:
    return math.exp(-((p[0] - a[0]) ** 2 + (p[1] - a[1]) ** 2) / (2 * SIGMA**2))


def test_anchor_layout():
    anchors = anchor_positions()
    assert anchors.shape == (16, 2)
    assert torch.allclose(anchors[0], torch.tensor([0.125, 0.125]))
    assert torch.allclose(anchors[1], torch.tensor([0.375, 0.125]))  # x fastest
    assert torch.allclose(anchors[4], torch.tensor([0.125, 0.375]))
    assert torch.allclose(anchors[15], torch.tensor([0.875, 0.875]))


def test_tokens_hand_computed():
    emb = torch.tensor([[1.0, 0.0], [0.0, 2.0], [float("nan"), 5.0]])  # third robot inactive
    pos = torch.tensor([[0.125, 0.125], [0.875, 0.375], [0.5, 0.5]])
    active = torch.tensor([True, True, False])
    z = tokenize(emb, pos, active)
    assert z.shape == (17, 3)
    assert torch.allclose(z[0], torch.tensor([0.5, 1.0, 1.0]))  # global mean + mass 1
    anchors = anchor_positions().tolist()
    for k, a in enumerate(anchors):
        w0, w1 = _weight(pos[0].tolist(), a), _weight(pos[1].tolist(), a)
        expected = [w0 * 1.0 / (w0 + w1), w1 * 2.0 / (w0 + w1), (w0 + w1) / 2]
        assert torch.allclose(z[1 + k], torch.tensor(expected), atol=1e-6), k
    assert torch.isfinite(z).all()


def test_permutation_invariance_batching_and_empty_set():
    g = torch.Generator().manual_seed(0)
    emb = torch.randn(3, 2, 9, 64, generator=g)
    pos = torch.rand(3, 2, 9, 2, generator=g)
    active = torch.rand(3, 2, 9, generator=g) > 0.3
    active[1, 1] = False  # an empty active set
    z = tokenize(emb, pos, active)
    assert z.shape == (3, 2, 17, 65)
    assert torch.equal(z[1, 1], torch.zeros(17, 65))
    perm = torch.randperm(9, generator=g)
    assert torch.allclose(tokenize(emb[..., perm, :], pos[..., perm, :], active[..., perm]), z, atol=1e-5)
    assert torch.allclose(tokenize(emb[2, 0], pos[2, 0], active[2, 0]), z[2, 0])
    # Adding an inactive robot changes nothing.
    emb_x = torch.cat([emb, torch.full((3, 2, 1, 64), 7.0)], dim=-2)
    pos_x = torch.cat([pos, torch.zeros(3, 2, 1, 2)], dim=-2)
    act_x = torch.cat([active, torch.zeros(3, 2, 1, dtype=torch.bool)], dim=-1)
    assert torch.allclose(tokenize(emb_x, pos_x, act_x), z)


def test_raw_field_shares_weights_and_mass():
    g = torch.Generator().manual_seed(1)
    feats = torch.rand(4, 10, 6, generator=g)
    pos = feats[..., :2]
    active = torch.rand(4, 10, generator=g) > 0.2
    r = raw_field(feats, pos, active)
    z = tokenize(torch.randn(4, 10, 64, generator=g), pos, active)
    assert r.shape == (4, 17, 7) and r[0].numel() == 119
    assert torch.allclose(r[..., -1], z[..., -1])  # same relative-density mass coordinate
    # Global token of the raw field is the active mean of (x, y, vx, vy, qx, qy).
    mean0 = feats[0][active[0]].mean(dim=0)
    assert torch.allclose(r[0, 0, :6], mean0, atol=1e-6)
