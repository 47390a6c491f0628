"""Role-conditioned recursive predictor h -> (Z_hat_{t+2}, Z_hat_{t+4}), 17 tokens x 65."""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from agents.config import AgentConfig


class CollectivePredictor(nn.Module):
    """Forecasts every target token from the receiver's own memory h only.

    First layer for token role k at horizon step s:
        u = W_h h + b + role[k] + horizon[s] (+ W_z sg(z_{s-1,k}) for s > 0)
    then ReLU -> Linear(hidden, 65): one hidden layer per role. The predictor runs on 2 x 17 tokens
    per robot and dominates the cost of a stage-1 step, so its depth is what the 15-minute paper run
    pays for; the capacity the paper's deployed count implies sits in the (frozen, precomputed)
    encoder instead, where it costs nothing during stage 1.
    ReLU rather than GELU: its activation passes are about a quarter cheaper than GELU's on CPU.
    The role and horizon embeddings enter as additive biases, so W_h h is computed once per robot
    and all 17 roles share one batched matmul per layer. The t+4 step reads the detached t+2 token
    of the same role (stop-gradient through the first prediction).
    27,457 parameters at paper widths.
    """

    def __init__(self, cfg: AgentConfig) -> None:
        super().__init__()
        self.n_tokens = cfg.n_tokens
        self.token_dim = cfg.token_dim
        self.n_horizons = cfg.n_horizons
        self.in_memory = nn.Linear(cfg.memory, cfg.hidden)
        self.role_embedding = nn.Parameter(torch.zeros(cfg.n_tokens, cfg.hidden))  # [17, 128]
        self.horizon_embedding = nn.Parameter(torch.zeros(cfg.n_horizons, cfg.hidden))  # [2, 128]
        self.in_previous = nn.Linear(cfg.token_dim, cfg.hidden, bias=False)
        self.trunk = nn.Sequential(
            nn.ReLU(),
            nn.Linear(cfg.hidden, cfg.token_dim),
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """h[..., 64] -> Z_hat[..., n_horizons, 17, 65]."""
        lead = h.shape[:-1]
        # Parameters are read once and the layers applied functionally (same ops as the modules):
        # a robot runs this at batch 1, where module-call overhead is a large part of the cost.
        first, readout = self.in_memory, self.trunk[1]
        readout_weight, readout_bias = readout.weight, readout.bias
        previous_weight_t = self.in_previous.weight.t()  # [65, 128]
        base = F.linear(h.reshape(-1, h.shape[-1]), first.weight, first.bias).unsqueeze(-2)  # [M, 1, 128]
        # Role + horizon biases of every horizon in one tiny op: [H, 17, 128].
        role_bias = self.role_embedding + self.horizon_embedding.unsqueeze(-2)
        outputs: list[torch.Tensor] = []
        previous: torch.Tensor | None = None
        for step in range(self.n_horizons):
            # Adding the bias to the broadcast base is the only full-size add of the first layer.
            pre = base + role_bias[step]  # [M, 17, 128]
            if previous is not None:
                # One GEMM that accumulates W_z sg(z_{t+2}) onto pre (beta = 1).
                pre = torch.addmm(
                    pre.reshape(-1, pre.shape[-1]), previous.detach().reshape(-1, self.token_dim),
                    previous_weight_t,
                ).reshape(pre.shape)  # [M, 17, 128]
            # In-place ReLU: pre is a fresh temporary that neither add nor addmm needs for backward.
            previous = F.linear(torch.relu_(pre), readout_weight, readout_bias)  # [M, 17, 65]
            outputs.append(previous)
        z = torch.stack(outputs, dim=-3)  # [M, H, 17, 65]
        return z.reshape(*lead, self.n_horizons, self.n_tokens, self.token_dim)  # [..., H, 17, 65]
