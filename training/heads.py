"""Training-only heads: receiver anchor, Future-Recon raw decoder, stage-0 mean-target head.

None of these is deployed (they never enter ``agents.Agent``). Each reads a horizon one-hot so one
small MLP serves both horizons. Sizes at paper widths (horizons (2, 4)):
- AnchorHead        [h 64, onehot 2] -> 128 -> 128 -> 64        33,344 parameters
- RawDecoder        per token [z 65, onehot 2] -> 128 -> 7       9,607 parameters (paper: 9,607)
- MeanTargetHead    [h 64, onehot 2] -> 128 -> 64               16,832 parameters (stage 0 only)
"""
from __future__ import annotations

import torch
from torch import nn

from agents.agent import initialize_parameters_
from agents.config import AgentConfig

RAW_TOKEN_DIM = 7  # (x, y, vx, vy, qx, qy) + mass
# Seed streams for the training-only heads, derived from the stage-1 seed so that the anchor head
# is bitwise identical across methods while the raw decoder draws from its own stream.
_ANCHOR_STREAM = 1_000_003
_DECODER_STREAM = 2_000_003
_MEAN_TARGET_STREAM = 3_000_017


def _with_horizon(x: torch.Tensor, n_horizons: int) -> torch.Tensor:
    """x[..., D] -> [..., H, D + H]: x repeated per horizon with that horizon's one-hot appended."""
    onehot = torch.eye(n_horizons, dtype=x.dtype, device=x.device)  # [H, H]
    repeated = x.unsqueeze(-2).expand(*x.shape[:-1], n_horizons, x.shape[-1])  # [..., H, D]
    return torch.cat([repeated, onehot.expand(*x.shape[:-1], n_horizons, n_horizons)], dim=-1)


class AnchorHead(nn.Module):
    """Receiver anchor: h_t^i [..., 64] -> e_hat_{t+h}^i [..., H, 64] (the receiver's own future e)."""

    def __init__(self, cfg: AgentConfig, *, seed: int = 0) -> None:
        super().__init__()
        self.n_horizons = cfg.n_horizons
        self.net = nn.Sequential(
            nn.Linear(cfg.memory + cfg.n_horizons, cfg.hidden),
            nn.GELU(),
            nn.Linear(cfg.hidden, cfg.latent),
        )
        initialize_parameters_(self, torch.Generator().manual_seed(int(seed) + _ANCHOR_STREAM))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """h[..., 64] -> [..., H, 64]."""
        return self.net(_with_horizon(h, self.n_horizons))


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
        n_h, n_tok = z_hat.shape[-3], z_hat.shape[-2]
        if n_h != self.n_horizons:
            raise ValueError(f"expected {self.n_horizons} horizons, got {n_h}")
        onehot = torch.eye(n_h, dtype=z_hat.dtype, device=z_hat.device)[:, None, :]  # [H, 1, H]
        onehot = onehot.expand(*z_hat.shape[:-3], n_h, n_tok, n_h)  # [..., H, 17, H]
        return self.net(torch.cat([z_hat, onehot], dim=-1))  # [..., H, 17, 7]


class MeanTargetHead(nn.Module):
    """Stage-0 head: h_t^i [..., 64] -> predicted active-set mean of target embeddings [..., H, 64]."""

    def __init__(self, cfg: AgentConfig, *, seed: int = 0) -> None:
        super().__init__()
        self.n_horizons = cfg.n_horizons
        self.net = nn.Sequential(
            nn.Linear(cfg.memory + cfg.n_horizons, cfg.hidden),
            nn.GELU(),
            nn.Linear(cfg.hidden, cfg.latent),
        )
        initialize_parameters_(self, torch.Generator().manual_seed(int(seed) + _MEAN_TARGET_STREAM))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """h[..., 64] -> [..., H, 64]."""
        return self.net(_with_horizon(h, self.n_horizons))
