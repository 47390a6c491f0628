"""Helpers of the planner tests: small planners with varied choices, written like trained ones."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from agents.agent import Agent
from agents.config import AgentConfig
from agents.planner import Planner
from physics_server.branches import PlanGrid


def make_planner(seed: int = 0, scale: float = 0.02) -> Planner:
    """A random agent + planner over PlanGrid's plans, its plan encoder and head perturbed (seeded)
    so that the robots' choices differ between plans, robots and steps."""
    grid = PlanGrid()
    plans = torch.tensor(grid.alphas().reshape(grid.n_plans, -1), dtype=torch.float32)  # [25, 16]
    planner = Planner(Agent(AgentConfig(), seed=seed), plans, seed=seed)
    gen = torch.Generator().manual_seed(seed + 101)
    with torch.no_grad():
        for p in list(planner.plan_encoder.parameters()) + list(planner.head.parameters()):
            p.add_(scale * torch.randn(p.shape, generator=gen))
    return planner.eval()


def write_planner(folder: Path, seed: int = 0, replan_every: int = 4, grid: dict | None = None) -> Path:
    """``folder/planner.pt`` + ``manifest.json`` as ``swarm-train planner`` writes them; returns folder."""
    folder.mkdir(parents=True, exist_ok=True)
    make_planner(seed).export(folder / "planner.pt", {"grid": grid or PlanGrid().to_dict(),
                                                      "replan_every": replan_every, "seed": seed})
    (folder / "manifest.json").write_text(json.dumps({"command": "tests", "seed": seed}))
    return folder
