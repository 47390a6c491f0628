"""Stage-1 objectives (paper eqs. 5-7) and the stage-0 mean-target objective.

Shapes (receiver-indexed): predictions are [B, N, H, ...] with H = |{2, 4}|; a common target
is [B, H, ...]. ``active_t[B, N]`` marks V_t^b; ``active_future[B, N, H]`` marks V_{t+h}^b.
Targets are always detached (sg). Normalisations:
    M_Z = max(1, |H| * sum_b |V_t^b|),  D_Z = 1105 (L_CS),  D_R = 119 (L_FR),
    M_e = max(1, |Q|), Q = {(b, i, h): i in V_t^b and V_{t+h}^b},  D_e = 64 (L_anchor).
A shard of a batch (``training.data_parallel``) passes the whole batch's ``LossNormalisers``, so
the shards' losses sum to the batch loss.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from swarm_common.strict_keys import checked_fields

METHODS = ("cs-jepa", "future-recon")


@dataclass(frozen=True)
class ObjectiveConfig:
    """Loss weights: lambda = 2 for the receiver anchor (both methods); agreement fixed at 0."""

    anchor_weight: float = 2.0
    agreement_weight: float = 0.0

    def __post_init__(self) -> None:
        if self.anchor_weight < 0:
            raise ValueError(f"anchor_weight must be >= 0, got {self.anchor_weight}")
        if self.agreement_weight < 0:
            raise ValueError(f"agreement_weight must be >= 0, got {self.agreement_weight}")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ObjectiveConfig":
        """Build from a dict; unknown keys are an error."""
        return cls(**checked_fields(cls, data))


@dataclass(frozen=True)
class LossNormalisers:
    """M_Z and M_e of one batch (see the module docstring)."""

    m_z: float
    m_e: float


def loss_normalisers(active_t: torch.Tensor, active_future: torch.Tensor) -> LossNormalisers:
    """M_Z and M_e of receivers ``active_t[B, N]`` with ``active_future[B, N, H]``."""
    n_horizons = active_future.shape[-1]
    query = active_t.unsqueeze(-1) & active_future  # [B, N, H] = Q
    return LossNormalisers(m_z=target_normaliser(active_t, n_horizons, None), m_e=anchor_normaliser(query, None))


def target_normaliser(active_t: torch.Tensor, n_horizons: int, normalisers: LossNormalisers | None = None) -> float:
    """M_Z: the given batch's, else that of receivers ``active_t`` over ``n_horizons`` horizons."""
    if normalisers is not None:
        return normalisers.m_z
    return max(1.0, float(n_horizons) * float(active_t.sum()))


def anchor_normaliser(query: torch.Tensor, normalisers: LossNormalisers | None = None) -> float:
    """M_e: the given batch's, else that of the query mask ``Q`` itself."""
    if normalisers is not None:
        return normalisers.m_e
    return max(1.0, float(query.sum()))


def _squared_error_per_item(pred: torch.Tensor, target: torch.Tensor, item_dims: int) -> torch.Tensor:
    """Sum of squared differences over the last ``item_dims`` axes."""
    diff = pred - target.detach()
    return (diff * diff).flatten(start_dim=diff.dim() - item_dims).sum(dim=-1)


class _MaskedSquaredErrorSum(torch.autograd.Function):
    """sum over kept rows of ||pred - target||^2 * scale, target broadcast over the receiver axis.

    A hand-written backward (one pass: 2 scale diff over kept rows) replaces autograd's graph of
    sub/mul/sum/where, whose backward makes several full passes over the [B, N, H, 17, 65] tensor.
    """

    @staticmethod
    def forward(ctx, pred: torch.Tensor, target: torch.Tensor, keep: torch.Tensor, scale: float,
                item_dims: int) -> torch.Tensor:
        diff = pred - target  # [B, N, H, *item], target broadcast (never expanded)
        err = diff.square().flatten(start_dim=diff.dim() - item_dims).sum(dim=-1)  # [B, N, H]
        ctx.save_for_backward(diff, keep)
        ctx.scale, ctx.item_dims = scale, item_dims
        return torch.where(keep, err, torch.zeros((), dtype=err.dtype)).sum() * scale  # inactive rows never count

    @staticmethod
    def backward(ctx, grad_total: torch.Tensor):
        diff, keep = ctx.saved_tensors
        row_weight = keep.to(diff.dtype) * (2.0 * ctx.scale * grad_total)  # [B, N, H]
        row_weight = row_weight.reshape(*row_weight.shape, *([1] * ctx.item_dims))  # [B, N, H, 1, ...]
        grad_pred = torch.where(row_weight != 0, diff * row_weight, torch.zeros((), dtype=diff.dtype))
        return grad_pred, None, None, None, None


def _common_target_loss(pred: torch.Tensor, target: torch.Tensor, active_t: torch.Tensor, item_dims: int,
                        normalisers: LossNormalisers | None = None) -> torch.Tensor:
    """(1/M_Z) sum_{b, i in V_t, h} ||pred_bih - sg(target_bh)||^2 / D; pred [B,N,H,*], target [B,H,*]."""
    n_horizons = pred.shape[2]
    width = 1
    for size in pred.shape[pred.dim() - item_dims :]:
        width *= size
    keep = active_t.unsqueeze(-1).expand(*pred.shape[:3])  # [B, N, H]
    m_z = target_normaliser(active_t, n_horizons, normalisers)
    return _MaskedSquaredErrorSum.apply(pred, target.detach().unsqueeze(1), keep, 1.0 / (m_z * width), item_dims)


def collective_state_loss(z_hat: torch.Tensor, z_target: torch.Tensor, active_t: torch.Tensor,
                          normalisers: LossNormalisers | None = None) -> torch.Tensor:
    """L_CS (eq. 5): z_hat[B,N,H,17,65], z_target[B,H,17,65], active_t[B,N] bool -> scalar."""
    return _common_target_loss(z_hat, z_target, active_t, item_dims=2, normalisers=normalisers)


def future_recon_loss(r_hat: torch.Tensor, r_target: torch.Tensor, active_t: torch.Tensor,
                      normalisers: LossNormalisers | None = None) -> torch.Tensor:
    """L_FR reconstruction term (eq. 7): r_hat[B,N,H,17,7], r_target[B,H,17,7], active_t[B,N] -> scalar."""
    return _common_target_loss(r_hat, r_target, active_t, item_dims=2, normalisers=normalisers)


def anchor_loss(
    e_hat: torch.Tensor, e_future: torch.Tensor, active_t: torch.Tensor, active_future: torch.Tensor,
    normalisers: LossNormalisers | None = None,
) -> torch.Tensor:
    """L_anchor (eq. 6): e_hat[B,N,H,64], e_future[B,N,H,64] (frozen e_{t+h}^i), active_t[B,N],
    active_future[B,N,H] -> scalar; only receivers active at t and t+h count."""
    err = _squared_error_per_item(e_hat, e_future, item_dims=1)  # [B, N, H]
    query = active_t.unsqueeze(-1) & active_future  # [B, N, H] = Q
    err = torch.where(query, err, torch.zeros((), dtype=err.dtype))
    m_e = anchor_normaliser(query, normalisers)
    return err.sum() / (m_e * e_hat.shape[-1])


def agreement_loss(z_hat: torch.Tensor, active_t: torch.Tensor,
                   normalisers: LossNormalisers | None = None) -> torch.Tensor:
    """Within-window dispersion of the receivers' predictions around their active mean (eq. 5
    normalisation). Weight 0 in the paper; provided so the ablation is a config change only."""
    mask = active_t.to(z_hat.dtype)[:, :, None, None, None]  # [B, N, 1, 1, 1]
    count = mask.sum(dim=1, keepdim=True).clamp_min(1.0)  # [B, 1, 1, 1, 1]
    masked = torch.where(mask > 0, z_hat, torch.zeros((), dtype=z_hat.dtype))
    centre = masked.sum(dim=1, keepdim=True) / count  # [B, 1, H, 17, 65]
    diff = (masked - centre) * mask
    m_z = target_normaliser(active_t, z_hat.shape[2], normalisers)
    return (diff * diff).sum() / (m_z * z_hat.shape[-1] * z_hat.shape[-2])


def stage1_loss(
    method: str,
    *,
    z_hat: torch.Tensor,
    target: torch.Tensor,
    e_hat: torch.Tensor,
    e_future: torch.Tensor,
    active_t: torch.Tensor,
    active_future: torch.Tensor,
    cfg: ObjectiveConfig = ObjectiveConfig(),
    r_hat: torch.Tensor | None = None,
    normalisers: LossNormalisers | None = None,
) -> dict[str, torch.Tensor]:
    """Total stage-1 loss: L_CS + lambda L_anchor (cs-jepa) or L_FR + lambda L_anchor (future-recon).

    ``target`` is Z_{t+h} [B,H,17,65] for cs-jepa and R_{t+h} [B,H,17,7] for future-recon, where
    ``r_hat`` (the raw decoder applied to z_hat) is required. Returns {"total", "target", "anchor",
    "agreement"}; the agreement term is only computed when its weight is non-zero. ``normalisers``
    (a whole batch's, when these tensors are one shard of it) replace the tensors' own.
    """
    if method == "cs-jepa":
        target_term = collective_state_loss(z_hat, target, active_t, normalisers)
    elif method == "future-recon":
        if r_hat is None:
            raise ValueError("future-recon needs r_hat (raw decoder output)")
        target_term = future_recon_loss(r_hat, target, active_t, normalisers)
    else:
        raise ValueError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")
    anchor_term = anchor_loss(e_hat, e_future, active_t, active_future, normalisers)
    total = target_term + cfg.anchor_weight * anchor_term
    agreement = torch.zeros((), dtype=total.dtype)
    if cfg.agreement_weight != 0.0:
        agreement = agreement_loss(z_hat, active_t, normalisers)
        total = total + cfg.agreement_weight * agreement
    return {"total": total, "target": target_term, "anchor": anchor_term, "agreement": agreement}


def active_set_mean(emb: torch.Tensor, active: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Mean of ``emb`` over the robot axis ``dim`` restricted to ``active`` (0 for an empty set)."""
    mask = active.unsqueeze(-1).to(emb.dtype)
    masked = torch.where(active.unsqueeze(-1), emb, torch.zeros((), dtype=emb.dtype))
    return masked.sum(dim=dim) / mask.sum(dim=dim).clamp_min(1.0)


def mean_target_loss(
    pred: torch.Tensor, target_emb: torch.Tensor, active_t: torch.Tensor, active_future: torch.Tensor
) -> torch.Tensor:
    """Stage-0 objective: each receiver predicts the active-set mean of the (EMA, stop-gradient)
    target encoder's future embeddings. pred[B,N,H,64], target_emb[B,N,H,64] = target_encoder(o_{t+h}),
    active_t[B,N], active_future[B,N,H] -> scalar, normalised like L_CS with D = 64."""
    target_mean = active_set_mean(target_emb.detach(), active_future, dim=1)  # [B, H, 64]
    return _common_target_loss(pred, target_mean, active_t, item_dims=1)
