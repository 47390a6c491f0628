"""Local self-observation encoder o_t^i -> e_t^i (frozen in stage 1)."""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from agents.config import ENCODER_CHANNELS, AgentConfig


class LocalEncoder(nn.Module):
    """MLP from a robot's own observation to its 64-D embedding.

    Only the first ``ENCODER_CHANNELS`` (= 7: position, velocity, task vector, active bit) channels
    are read. The episode clock (7) and the action channels (8, 9) are sliced away before the first
    layer, so they have no weights by construction and even NaN there cannot reach e.
    Shape: 7 -> hidden -> hidden -> hidden -> hidden -> latent with GELU (58,816 parameters at
    paper widths). It is frozen in stage 1 and its outputs are precomputed once, so its depth costs
    nothing there; it carries most of the deployed capacity.
    """

    preserve_scale_init = True  # He-uniform weights (see agents.agent.initialize_parameters_)

    def __init__(self, cfg: AgentConfig) -> None:
        super().__init__()
        self.obs_dim = cfg.obs_dim
        self.net = nn.Sequential(
            nn.Linear(ENCODER_CHANNELS, cfg.hidden),
            nn.GELU(),
            nn.Linear(cfg.hidden, cfg.hidden),
            nn.GELU(),
            nn.Linear(cfg.hidden, cfg.hidden),
            nn.GELU(),
            nn.Linear(cfg.hidden, cfg.hidden),
            nn.GELU(),
            nn.Linear(cfg.hidden, cfg.latent),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs[..., obs_dim] -> e[..., latent]."""
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"observation width {obs.shape[-1]} != obs_dim {self.obs_dim}")
        x = obs[..., :ENCODER_CHANNELS]  # [..., 7]
        # The layers are applied functionally: a robot runs this at batch 1, where nine nested
        # module calls cost about a third of the encoder's time (same ops, same numbers).
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                x = F.linear(x, layer.weight, layer.bias)  # [..., hidden] (last: [..., 64])
            else:
                x = F.gelu(x, approximate=layer.approximate)
        return x  # [..., 64]
