"""The action-conditioned agent step: a robot's own plan conditions its collective prediction.

    h_a   = h + PlanEncoder(alpha)                 h [..., 64], alpha [..., W] -> [..., 64]
    Z_a   = predictor(h_a)                         the frozen predictor -> [..., H, 17, 65]
    u_hat = ValueReadout([Z_a(t + H_max), alpha])  a linear (ridge-fitted) readout -> [...]

A plan is a vector of W numbers: the S per-step modulations of the value study, or a closed-loop
plan's [S, axes] flattened.

The encoder's last layer starts at zero, so before training Z_a is the plain prediction. Plans are
an ordinary batch axis: a robot scores its P plans as h expanded to [P, 1, 64] with alpha [P, 1, W];
nothing here pools robots or plans.
"""
from __future__ import annotations

import torch
from torch import nn

from agents.agent import Agent, initialize_parameters_
from agents.config import AgentConfig

# Seed stream of the plan encoder (disjoint from the agent's and the training heads' streams).
_PLAN_ENCODER_STREAM = 4_000_037


class PlanEncoder(nn.Module):
    """alpha [..., W] -> additive memory offset [..., memory]: Linear -> ReLU -> Linear (zero-init)."""

    def __init__(self, cfg: AgentConfig, plan_width: int, *, seed: int = 0) -> None:
        super().__init__()
        if not isinstance(plan_width, int) or isinstance(plan_width, bool) or plan_width < 1:
            raise ValueError(f"plan width must be a positive int, got {plan_width!r}")
        self.plan_width = plan_width
        self.net = nn.Sequential(nn.Linear(plan_width, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.memory))
        initialize_parameters_(self, torch.Generator().manual_seed(int(seed) + _PLAN_ENCODER_STREAM))
        with torch.no_grad():
            self.net[2].weight.zero_()
            self.net[2].bias.zero_()

    def forward(self, alphas: torch.Tensor) -> torch.Tensor:
        """alphas [..., W] -> [..., memory]."""
        if alphas.shape[-1] != self.plan_width:
            raise ValueError(f"plans have width {alphas.shape[-1]}, the plan encoder expects {self.plan_width}")
        return self.net(alphas)


class ValueReadout(nn.Module):
    """u_hat = w . [Z_a at the last horizon (flattened), alpha] + b (weights set by a ridge fit)."""

    def __init__(self, cfg: AgentConfig, plan_width: int) -> None:
        super().__init__()
        self.n_features = cfg.target_dim + plan_width
        self.linear = nn.Linear(self.n_features, 1)
        with torch.no_grad():
            self.linear.weight.zero_()
            self.linear.bias.zero_()

    @staticmethod
    def features(z_a: torch.Tensor, alphas: torch.Tensor) -> torch.Tensor:
        """z_a [..., H, 17, 65], alphas [..., W] -> [..., 1105 + W] (the last horizon's tokens, then the plan)."""
        return torch.cat((z_a[..., -1, :, :].flatten(-2), alphas.to(z_a.dtype)), dim=-1)

    def forward(self, z_a: torch.Tensor, alphas: torch.Tensor) -> torch.Tensor:
        """z_a [..., H, 17, 65], alphas [..., W] -> u_hat [...]."""
        return self.linear(self.features(z_a, alphas)).squeeze(-1)

    def set_weights(self, weight: torch.Tensor, bias: float) -> None:
        """Install a fitted readout: weight [1105 + W], bias (scalar)."""
        if tuple(weight.shape) != (self.n_features,):
            raise ValueError(f"readout weight has shape {tuple(weight.shape)}, expected ({self.n_features},)")
        with torch.no_grad():
            self.linear.weight.copy_(weight.reshape(1, -1))
            self.linear.bias.fill_(float(bias))


class ActionConditionedAgent(nn.Module):
    """The deployed agent plus its plan encoder and value readout (``agent`` stays frozen)."""

    def __init__(self, agent: Agent, plan_width: int, *, seed: int = 0) -> None:
        super().__init__()
        self.agent = agent
        self.plan_encoder = PlanEncoder(agent.cfg, plan_width, seed=seed)
        self.readout = ValueReadout(agent.cfg, plan_width)
        for param in self.agent.parameters():
            param.requires_grad_(False)

    @property
    def plan_width(self) -> int:
        """Numbers per plan."""
        return self.plan_encoder.plan_width

    def step(self, obs: torch.Tensor, neighbor_mean: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """The one agent step (plans do not enter the memory that is sent): see ``Agent.step``."""
        return self.agent.step(obs, neighbor_mean, h)

    def predict_conditioned(self, h: torch.Tensor, alphas: torch.Tensor) -> torch.Tensor:
        """h [B, N, 64], alphas [B, N, W] -> Z_a [B, N, H, 17, 65] (receiver i under its own plan)."""
        return self.agent.predict_collective(h + self.plan_encoder(alphas))

    def value(self, h: torch.Tensor, alphas: torch.Tensor) -> torch.Tensor:
        """h [B, N, 64], alphas [B, N, W] -> u_hat [B, N]."""
        return self.readout(self.predict_conditioned(h, alphas), alphas)

    def score_plans(self, h: torch.Tensor, alphas: torch.Tensor) -> torch.Tensor:
        """One robot's memory h [64] and its candidate plans alphas [P, W] -> u_hat [P], as one batch of P."""
        plans = alphas.shape[0]
        return self.value(h.reshape(1, 1, -1).expand(plans, 1, -1), alphas.reshape(plans, 1, -1)).reshape(plans)
