"""Stage-0 anti-collapse pieces: EMA target update, variance hinge, collapse metrics.

Guard used in stage 0 (documented reading of the paper's "mean-target CS-JEPA encoder"):
1. the target encoder is an EMA of the online encoder and its outputs are stop-gradient targets
   (I-JEPA / BYOL style), so the trivial solution is not directly reachable through the target;
2. a VICReg-style variance hinge mean_d relu(floor - std_d) on the online embeddings of active
   robots keeps every dimension spread out (``variance_hinge``);
3. ``collapse_metrics`` (mean per-dimension std and effective rank) is logged to detect collapse.
"""
from __future__ import annotations

import torch
from torch import nn


@torch.no_grad()
def ema_update(target: nn.Module, online: nn.Module, decay: float) -> None:
    """target <- decay * target + (1 - decay) * online, parameter by parameter (buffers copied)."""
    if not 0.0 <= decay <= 1.0:
        raise ValueError(f"EMA decay must be in [0, 1], got {decay}")
    target_params = dict(target.named_parameters())
    online_params = dict(online.named_parameters())
    if target_params.keys() != online_params.keys():
        raise ValueError("EMA target and online modules have different parameters")
    for name, param in target_params.items():
        param.mul_(decay).add_(online_params[name].detach(), alpha=1.0 - decay)
    online_buffers = dict(online.named_buffers())
    for name, buf in target.named_buffers():
        buf.copy_(online_buffers[name])


def variance_hinge(emb: torch.Tensor, floor: float = 1.0, eps: float = 1e-4) -> torch.Tensor:
    """VICReg variance term: emb[M, D] -> mean_d relu(floor - sqrt(var_d + eps)); 0 if M < 2."""
    if emb.shape[0] < 2:
        return emb.sum() * 0.0
    std = torch.sqrt(emb.var(dim=0) + eps)  # [D]
    return torch.relu(floor - std).mean()


@torch.no_grad()
def collapse_metrics(emb: torch.Tensor) -> dict[str, float]:
    """emb[M, D] -> {"std_mean": mean per-dim std, "effective_rank": exp(entropy of normalised
    singular values of the centred batch)} (Roy & Vetterli); rank 1 / std 0 means collapse."""
    emb = emb.detach().to(torch.float64).reshape(-1, emb.shape[-1])
    if emb.shape[0] < 2:
        return {"std_mean": 0.0, "effective_rank": 0.0}
    std_mean = float(emb.std(dim=0).mean())
    singular = torch.linalg.svdvals(emb - emb.mean(dim=0))  # [min(M, D)]
    total = singular.sum()
    if total <= 0:
        return {"std_mean": std_mean, "effective_rank": 0.0}
    p = singular / total
    p = p[p > 0]
    return {"std_mean": std_mean, "effective_rank": float(torch.exp(-(p * p.log()).sum()))}
