"""Privileged target path: permutation-invariant set tokenizer (paper eq. 4) and the raw field.

Tokens (17): index 0 is the global token, 1..16 the 4x4 spatial anchors at the cell centres
(0.125, 0.375, 0.625, 0.875) of the normalised arena, ordered row-major with x fastest
(anchor k = 1 + 4 * iy + ix). Each token is [weighted mean feature, mass]:
- global: the active-set mean feature, mass 1.0;
- anchor k: sum_j w_jk f_j / sum_j w_jk and sum_j w_jk / |V| with w_jk = exp(-|p_j - a_k|^2 / (2 sigma^2)).
Only active robots contribute; an empty active set gives all-zero tokens. Training-only: nothing
here is deployed.
"""
from __future__ import annotations

import torch

N_TOKENS = 17
GRID = 4
SIGMA = 0.22
RAW_FEATURES = 6  # x, y, vx, vy, qx, qy (observation channels 0..5)


def anchor_positions(grid: int = GRID, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Anchor centres [grid*grid, 2] (x, y), row-major with x fastest."""
    centres = (torch.arange(grid, dtype=dtype) + 0.5) / grid  # [4]: 0.125 .. 0.875
    ys, xs = torch.meshgrid(centres, centres, indexing="ij")  # [4, 4] each
    return torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1)  # [16, 2]


def set_tokens(features: torch.Tensor, pos: torch.Tensor, active: torch.Tensor, sigma: float = SIGMA) -> torch.Tensor:
    """Generic eq. (4) over any feature width: features[..., N, F], pos[..., N, 2], active[..., N]
    -> tokens[..., 17, F + 1]. Inactive robots' (possibly NaN / garbage) rows are ignored.
    """
    if features.shape[:-1] != pos.shape[:-1] or pos.shape[-1] != 2 or active.shape != features.shape[:-1]:
        raise ValueError(
            f"tokenizer shapes disagree: features {tuple(features.shape)}, pos {tuple(pos.shape)}, active {tuple(active.shape)}"
        )
    dtype = features.dtype
    mask = active.to(dtype)  # [..., N]
    # Zero the rows of inactive robots first so NaN there cannot propagate through 0 * NaN.
    feats = torch.where(active.unsqueeze(-1), features, torch.zeros((), dtype=dtype))  # [..., N, F]
    pos = torch.where(active.unsqueeze(-1), pos.to(dtype), torch.zeros((), dtype=dtype))  # [..., N, 2]
    count = mask.sum(dim=-1, keepdim=True)  # [..., 1] = |V|
    safe_count = count.clamp_min(1.0)
    nonempty = (count > 0).to(dtype)  # [..., 1]

    global_mean = (mask.unsqueeze(-1) * feats).sum(dim=-2) / safe_count  # [..., F]
    global_token = torch.cat([global_mean, nonempty], dim=-1)  # [..., F+1]

    anchors = anchor_positions(dtype=dtype).to(features.device)  # [16, 2]
    sq_dist = ((pos.unsqueeze(-2) - anchors) ** 2).sum(dim=-1)  # [..., N, 16]
    weights = torch.exp(-sq_dist / (2.0 * sigma**2)) * mask.unsqueeze(-1)  # [..., N, 16]
    weight_sum = weights.sum(dim=-2)  # [..., 16]
    weighted = torch.matmul(weights.transpose(-1, -2), feats)  # [..., 16, F]
    anchor_mean = weighted / weight_sum.clamp_min(torch.finfo(dtype).tiny).unsqueeze(-1)  # [..., 16, F]
    anchor_mean = anchor_mean * (weight_sum > 0).to(dtype).unsqueeze(-1)  # empty set -> 0
    anchor_mass = weight_sum / safe_count  # [..., 16]
    anchor_tokens = torch.cat([anchor_mean, anchor_mass.unsqueeze(-1)], dim=-1)  # [..., 16, F+1]
    return torch.cat([global_token.unsqueeze(-2), anchor_tokens], dim=-2)  # [..., 17, F+1]


def tokenize(emb: torch.Tensor, pos: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """Collective target Z: emb[..., N, 64] (target encoder of o_{t+h}), pos[..., N, 2], active[..., N]
    -> [..., 17, 65]."""
    return set_tokens(emb, pos, active)


def raw_field(obs_features: torch.Tensor, pos: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """Future-Recon target R: obs_features[..., N, 6] = (x, y, vx, vy, qx, qy) -> [..., 17, 7]."""
    if obs_features.shape[-1] != RAW_FEATURES:
        raise ValueError(f"raw_field expects {RAW_FEATURES} features, got {obs_features.shape[-1]}")
    return set_tokens(obs_features, pos, active)
