"""Helpers of the planner tests: small planners with varied choices, written like trained ones."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from agents.agent import Agent
from agents.config import AgentConfig
from agents.planner import Planner
from physics_server.branches import PlanGrid


def make_planner(seed: int = 0, plan_encoder_scale: float = 0.5, feature_gain: float = 30.0) -> Planner:
    """A random agent + planner over PlanGrid's plans whose scores come from the robot's memory only:
    the plan encoder perturbed (seeded), the head reading only the plan-conditioned prediction (its
    plan columns zeroed, the prediction's scaled by ``feature_gain``). Its best plan wins by a clear
    margin (no near ties for a parity check); which plan it is depends on the seed."""
    grid = PlanGrid()
    plans = torch.tensor(grid.alphas().reshape(grid.n_plans, -1), dtype=torch.float32)  # [25, 16]
    planner = Planner(Agent(AgentConfig(), seed=seed), plans, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in planner.plan_encoder.parameters():
            p.add_(plan_encoder_scale * torch.randn(p.shape, generator=gen))
        first = planner.head.net[0].weight  # [hidden, target_dim + plan width]
        features = first.shape[1] - plans.shape[1]
        first[:, features:] = 0.0
        first[:, :features] *= feature_gain
    return planner.eval()


def write_planner(folder: Path, seed: int = 0, replan_every: int = 4, grid: dict | None = None,
                  method: str | None = None) -> Path:
    """``folder/planner.pt`` + ``manifest.json`` as ``swarm-train planner`` writes them; returns folder."""
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"grid": grid or PlanGrid().to_dict(), "replan_every": replan_every, "seed": seed}
    make_planner(seed).export(folder / "planner.pt", meta if method is None else {**meta, "method": method})
    (folder / "manifest.json").write_text(json.dumps({"command": "tests", "seed": seed}))
    return folder
