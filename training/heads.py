"""Training-only heads: receiver anchor, Future-Recon raw decoder, stage-0 mean-target head.

None of these is deployed (they never enter ``agents.Agent``). Each reads a horizon one-hot so one
small MLP serves both horizons. Sizes at paper widths (horizons (2, 4)):
- AnchorHead        [h 64, onehot 2] -> 128 -> 64               16,832 parameters
- RawDecoder        per token [z 65, onehot 2] -> 128 -> 7       9,607 parameters (paper: 9,607)
- MeanTargetHead    [h 64, onehot 2] -> 128 -> 64               16,832 parameters (stage 0 only)
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from agents.agent import initialize_parameters_
from agents.config import AgentConfig

RAW_TOKEN_DIM = 7  # (x, y, vx, vy, qx, qy) + mass
# Seed streams for the training-only heads, derived from the stage-1 seed so that the anchor head
# is bitwise identical across methods while the raw decoder draws from its own stream.
_ANCHOR_STREAM = 1_000_003
_DECODER_STREAM = 2_000_003
_MEAN_TARGET_STREAM = 3_000_017


class _AddHorizonTokenBias(torch.autograd.Function):
    """x[P, H, T, D] += bias[H, 1, D] in place. Autograd's own reduction of the bias gradient over
    the non-adjacent axes (P, T) is a slow strided sum; here it is a contiguous column sum over P
    followed by a small sum over T."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        ctx.mark_dirty(x)
        return x.add_(bias)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        lead = grad.shape[-3:]  # (H, T, D)
        column_sum = grad.reshape(-1, lead.numel()).sum(dim=0)  # [H * T * D]
        return grad, column_sum.view(lead).sum(dim=1, keepdim=True)  # [H, 1, D]


def _first_layer_per_horizon(layer: nn.Linear, x: torch.Tensor, n_horizons: int) -> torch.Tensor:
    """``layer([x, onehot(h)])`` for every horizon h without building the concatenation.

    x[..., D] -> [..., H, hidden]. The one-hot columns of the weight only add column D + h, so the
    input is multiplied once (weight[:, :D]) and each horizon adds its own bias b + weight[:, D + h].
    Same parameters and values as the concatenated form.
    """
    width = x.shape[-1]
    projected = F.linear(x, layer.weight[:, :width])  # [..., hidden]
    horizon_bias = layer.bias + layer.weight[:, width:].t()  # [H, hidden]
    return projected.unsqueeze(-2) + horizon_bias  # [..., H, hidden]


class _HorizonHead(nn.Module):
    """h_t^i [..., 64] -> [..., H, 64]: [h, horizon one-hot] -> hidden -> latent, per horizon.

    Subclasses differ only in what they are trained to predict and in their init stream."""

    init_stream: int = 0

    def __init__(self, cfg: AgentConfig, *, seed: int = 0) -> None:
        super().__init__()
        self.n_horizons = cfg.n_horizons
        self.net = nn.Sequential(
            nn.Linear(cfg.memory + cfg.n_horizons, cfg.hidden),
            nn.GELU(),
            nn.Linear(cfg.hidden, cfg.latent),
        )
        initialize_parameters_(self, torch.Generator().manual_seed(int(seed) + self.init_stream))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """h[..., 64] -> [..., H, 64]."""
        hidden = _first_layer_per_horizon(self.net[0], h, self.n_horizons)  # [..., H, 128]
        return self.net[2](self.net[1](hidden))  # [..., H, 64]


class AnchorHead(_HorizonHead):
    """Receiver anchor: h_t^i [..., 64] -> e_hat_{t+h}^i [..., H, 64] (the receiver's own future e)."""

    init_stream = _ANCHOR_STREAM


class RawDecoder(nn.Module):
    """Future-Recon decoder, token-wise: Z_hat[..., H, 17, 65] -> R_hat[..., H, 17, 7]."""

    def __init__(self, cfg: AgentConfig, *, seed: int = 0) -> None:
        super().__init__()
        self.n_horizons = cfg.n_horizons
        self.net = nn.Sequential(
            nn.Linear(cfg.token_dim + cfg.n_horizons, cfg.hidden),
            nn.GELU(),
            nn.Linear(cfg.hidden, RAW_TOKEN_DIM),
        )
        initialize_parameters_(self, torch.Generator().manual_seed(int(seed) + _DECODER_STREAM))

    def forward(self, z_hat: torch.Tensor) -> torch.Tensor:
        """z_hat[..., H, 17, 65] -> [..., H, 17, 7]; the horizon one-hot is appended to each token."""
        n_h = z_hat.shape[-3]
        if n_h != self.n_horizons:
            raise ValueError(f"expected {self.n_horizons} horizons, got {n_h}")
        first = self.net[0]
        width = z_hat.shape[-1]
        # One GEMM over every token; horizon h's one-hot column becomes an additive bias.
        hidden = F.linear(z_hat, first.weight[:, :width])  # [..., H, 17, 128]
        horizon_bias = (first.bias + first.weight[:, width:].t()).unsqueeze(-2)  # [H, 1, 128]
        hidden = _AddHorizonTokenBias.apply(hidden, horizon_bias)  # [..., H, 17, 128]
        return self.net[2](self.net[1](hidden))  # [..., H, 17, 7]


class MeanTargetHead(_HorizonHead):
    """Stage-0 head: h_t^i [..., 64] -> predicted active-set mean of target embeddings [..., H, 64]."""

    init_stream = _MEAN_TARGET_STREAM
