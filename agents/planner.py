"""The receiver-local planner: a robot scores its candidate plans from its own memory and picks one.

    h [..., 64], plans [P, W]  ->  Z_a = predictor(h + PlanEncoder(plan))  ->  PlanHead([Z_a, plan])
                               ->  scores [..., P]  ->  argmax (ties: the lowest plan index)

Everything reads the robot's own memory; nothing pools robots, predictions or scores. A robot
scores its P plans as one batch of P. The plans (their vectors and what they mean, ``grid``: a
plain dict the runtime turns into law gains) travel inside the checkpoint, so a robot can only run
the plan grid its head was trained on.

Deployment file (``planner.pt``, kind "planner", agents.checkpoint): the agent's, the plan
encoder's and the head's tensors, the plan vectors, the agent config, and ``meta`` with the grid,
the replanning schedule and the provenance (command, seed, code version, dataset hash).
"""
from __future__ import annotations

import os

import torch
from torch import nn

from agents.agent import Agent, initialize_parameters_, state_shapes
from agents.checkpoint import (PLANNER_KIND, CheckpointError, agent_config_from_dict, check_state_shapes,
                               load_deploy, load_state_strict, save_deploy)
from agents.config import AgentConfig
from agents.plan_conditioning import PlanEncoder, ValueReadout

_PLAN_HEAD_STREAM = 5_000_011
_REQUIRED_META = ("grid", "replan_every")


class PlanHead(nn.Module):
    """[Z_a at the last horizon, plan] [..., 1105 + W] -> score [...]: Linear -> ReLU -> Linear."""

    def __init__(self, cfg: AgentConfig, plan_width: int, *, seed: int = 0) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(cfg.target_dim + plan_width, cfg.hidden), nn.ReLU(),
                                 nn.Linear(cfg.hidden, 1))
        initialize_parameters_(self, torch.Generator().manual_seed(int(seed) + _PLAN_HEAD_STREAM))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features).squeeze(-1)


class Planner(nn.Module):
    """Agent + plan encoder + plan head over a fixed set of plans ``plans [P, W]``."""

    def __init__(self, agent: Agent, plans: torch.Tensor, *, seed: int = 0) -> None:
        super().__init__()
        if plans.dim() != 2 or plans.shape[0] < 1:
            raise ValueError(f"plans must be [P, W] with P >= 1, got {tuple(plans.shape)}")
        self.agent = agent
        self.plan_encoder = PlanEncoder(agent.cfg, int(plans.shape[1]), seed=seed)
        self.head = PlanHead(agent.cfg, int(plans.shape[1]), seed=seed)
        self.register_buffer("plans", plans.to(torch.float32).clone())

    @property
    def n_plans(self) -> int:
        return int(self.plans.shape[0])

    def step(self, obs: torch.Tensor, neighbor_mean: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """The one agent step (``Agent.step``): plans never enter the memory that is sent."""
        return self.agent.step(obs, neighbor_mean, h)

    def scores(self, h: torch.Tensor) -> torch.Tensor:
        """h [B, N, 64] -> every plan's score [B, N, P] (receiver i's own memory only)."""
        b, n, width = h.shape
        plans = self.plans.expand(b * n, -1, -1)  # [B*N, P, W]
        h_p = h.reshape(b * n, 1, width).expand(-1, self.n_plans, -1)  # [B*N, P, 64]
        z_a = self.agent.predict_collective(h_p + self.plan_encoder(plans))  # [B*N, P, H, 17, 65]
        return self.head(ValueReadout.features(z_a, plans)).reshape(b, n, self.n_plans)

    def choose(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """h [B, N, 64] -> (chosen plan index [B, N] int64, scores [B, N, P])."""
        scores = self.scores(h)
        return torch.argmax(scores, dim=-1), scores  # argmax returns the first maximum

    # ----- deployment checkpoint -----
    def export(self, path: str | os.PathLike, meta: dict) -> None:
        """Write ``planner.pt`` atomically; ``meta`` must hold the grid and the replanning schedule."""
        missing = [k for k in _REQUIRED_META if k not in meta]
        if missing:
            raise ValueError(f"planner meta lacks {missing}")
        save_deploy(path, self.agent.cfg.to_dict(), self.state_dict(), meta, kind=PLANNER_KIND)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Planner":
        """Strictly load a planner checkpoint; any problem -> one-line CheckpointError. Its meta dict
        is ``planner.meta``."""
        payload = load_deploy(path, kind=PLANNER_KIND)
        source = str(path)
        cfg = agent_config_from_dict(payload["agent_config"], source)
        state, meta = payload["state_dict"], payload["meta"]
        missing = [k for k in _REQUIRED_META if k not in meta]
        if missing:
            raise CheckpointError(f"{source} is a planner checkpoint without {missing} in its meta")
        plans = state.get("plans")
        if plans is None or plans.dim() != 2 or plans.shape[0] < 1:
            raise CheckpointError(f"{source} holds no plan grid (a 'plans' tensor [P, W])")
        check_state_shapes(planner_state_shapes(cfg, tuple(plans.shape)), state, source)
        planner = cls(Agent(cfg), plans)
        load_state_strict(planner, state, source)
        planner.meta = meta
        planner.eval()
        return planner

    @staticmethod
    def load_meta(path: str | os.PathLike) -> dict:
        """The ``meta`` dict of a planner checkpoint (validated like ``load``)."""
        return load_deploy(path, kind=PLANNER_KIND)["meta"]


def planner_state_shapes(cfg: AgentConfig, plans_shape: tuple[int, int]) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every tensor of ``Planner(Agent(cfg), plans).state_dict()``, without weights."""
    shapes = {f"agent.{name}": shape for name, shape in state_shapes(cfg).items()}
    with torch.device("meta"):
        parts = {"plan_encoder": PlanEncoder(cfg, plans_shape[1]), "head": PlanHead(cfg, plans_shape[1])}
    shapes.update({f"{prefix}.{name}": tuple(t.shape) for prefix, part in parts.items()
                   for name, t in part.state_dict().items()})
    shapes["plans"] = tuple(plans_shape)
    return shapes
