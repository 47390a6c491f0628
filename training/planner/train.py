"""``swarm-train planner``: a deployable receiver-local planner from one trained stage-1 run.

    stage-1 RUN (frozen agent) + planner branches (the 5 x 5 cohesion-cruise grid, 0.8 s hold)
      1. condition: the plan encoder, by the run's own stage-1 objective on the branch futures
         (``training.value.conditioning``), agent frozen            -> OUT/conditioned.pt
      2. plan head: listwise + 0.25 score regression + 2.0 class-balanced plan loss on the branch
         scores, everything else frozen (``training.planner.heads``)  -> OUT/planner.pt, manifest.json

Resumable by phase (a finished phase is never run again; a finished run is a no-op). OUT also holds
``config.json`` (the resolved config), ``log.jsonl`` and ``test_metrics.json`` (the head's choices on
the test branches: top-1 agreement with the best plan, regret, within-list Pearson).
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch

from agents import ActionConditionedAgent, Agent
from agents.encoder import LocalEncoder
from agents.planner import Planner
from physics_server.branches import PlanGrid
from swarm_common.atomic import atomic_write_text
from training.checkpointing import atomic_save, file_sha256, load_checkpoint
from training.config import MAX_SEED, ConfigError, _Base
from training.data.writer import _provenance
from training.planner.heads import PlanLists, decision_metrics, train_plan_head
from training.stage1 import load_stage0
from training.value.branch_tensors import SizeGroupTensors, split_tensors
from training.value.conditioning import ValueConfig, train_conditioning
from training.value.readout import _feature_chunks

PLANNER_FILES = ("planner.pt", "manifest.json")


@dataclass(frozen=True)
class PlannerConfig(_Base):
    """Conditioning and plan-head training of one planner (paper preset values)."""

    stage: ClassVar[str] = "planner"
    method: str = "cs-jepa"
    seed: int = 0
    condition_epochs: int = 30
    condition_batch_size: int = 64
    condition_lr: float = 1e-3
    anchor_weight: float = 2.0
    head_epochs: int = 40
    head_batch_size: int = 64  # (context, receiver) lists per step
    head_lr: float = 1e-3
    listwise_weight: float = 1.0
    score_weight: float = 0.25
    plan_weight: float = 2.0
    replan_every: int = 4  # model steps a robot executes of its plan before it replans
    context: int = 16
    horizons: tuple[int, ...] = (2, 4)

    def validate(self) -> None:
        if self.method not in ("cs-jepa", "future-recon"):
            raise ConfigError(f"method must be cs-jepa or future-recon, got {self.method!r}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"seed must be an integer in 0..{MAX_SEED}, got {self.seed}")
        for name in ("condition_epochs", "condition_batch_size", "head_epochs", "head_batch_size", "replan_every",
                     "context"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("condition_lr", "head_lr"):
            if not math.isfinite(getattr(self, name)) or getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be a finite number > 0, got {getattr(self, name)}")
        for name in ("anchor_weight", "listwise_weight", "score_weight", "plan_weight"):
            if not math.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ConfigError(f"{name} must be a finite number >= 0, got {getattr(self, name)}")

    def conditioning(self) -> ValueConfig:
        return ValueConfig(method=self.method, seed=self.seed, epochs=self.condition_epochs,
                           batch_size=self.condition_batch_size, lr=self.condition_lr,
                           anchor_weight=self.anchor_weight, context=self.context, horizons=self.horizons)


PLANNER_PRESETS = {"paper": {}, "paper-v1": {}, "smoke": {"condition_epochs": 1, "head_epochs": 2}}
BRANCH_PRESET_OF = {"paper": "planner", "paper-v1": "planner-v1", "smoke": "planner-smoke"}


def planner_preset(name: str) -> PlannerConfig:
    if name not in PLANNER_PRESETS:
        raise ConfigError(f"unknown preset {name!r} (expected one of {', '.join(PLANNER_PRESETS)})")
    return PlannerConfig().replace(**PLANNER_PRESETS[name])


def _lists(model: ActionConditionedAgent, groups: dict[int, SizeGroupTensors], alphas_p: torch.Tensor) -> PlanLists:
    """Every (context, active receiver) list of a split: features [L, P, D], scores [L, P]."""
    from physics_server.branches import plan_scores

    feats, scores, sizes = [], [], []
    for group in groups.values():
        s = torch.from_numpy(plan_scores(group.utility.numpy(), alphas_p))  # [C, P]
        for ctx, features in _feature_chunks(model, group):  # features [c, P, N, D]
            active = group.active_t[ctx]  # [c, N]
            c_idx, r_idx = torch.nonzero(active, as_tuple=True)
            feats.append(features[c_idx, :, r_idx].float())  # [l, P, D]
            scores.append(s[ctx][c_idx])
            sizes.append(torch.full((len(c_idx),), group.n_robots))
    return PlanLists(torch.cat(feats), torch.cat(scores), torch.cat(sizes))


def train_planner(cfg: PlannerConfig, run_dir: str | Path, stage0_path: str | Path, branches, out_dir: str | Path,
                  command: str) -> dict:
    """Both phases (each skipped if already done); returns the summary dict written to test_metrics.json."""
    torch.manual_seed(cfg.seed)
    run_dir, out = Path(run_dir), Path(out_dir)
    grid = branches.config.family
    if not isinstance(grid, PlanGrid):
        raise ConfigError(f"the branch dataset holds {type(grid).__name__} plans, a planner needs the closed-loop "
                          f"PlanGrid (swarm-data branches --preset planner)")
    if cfg.replan_every > grid.horizon:
        raise ConfigError(f"replan_every {cfg.replan_every} exceeds the plans' {grid.horizon}-step hold")
    out.mkdir(parents=True, exist_ok=True)
    settings = {"planner": cfg.to_dict(), "stage1_run": str(run_dir), "branches": branches.sha256}
    config_path = out / "config.json"
    if config_path.is_file() and json.loads(config_path.read_text()) != settings:
        raise ConfigError(f"{out} holds a planner made with other settings; use another --out")
    atomic_write_text(config_path, json.dumps(settings, indent=1) + "\n")
    if all((out / f).is_file() for f in PLANNER_FILES):
        return json.loads((out / "test_metrics.json").read_text())
    start = time.perf_counter()
    agent = Agent.load(run_dir / "deploy.pt")
    target_encoder = LocalEncoder(agent.cfg)
    target_encoder.load_state_dict(load_stage0(stage0_path)["state"]["target_encoder"])
    alphas = grid.alphas()  # [P, S, 2]
    plans = torch.tensor(alphas.reshape(len(alphas), -1), dtype=torch.float32)  # [P, W]
    train = split_tensors(agent, target_encoder, cfg.method, branches.split("train"), cfg.context, cfg.horizons)
    model = ActionConditionedAgent(agent, plans.shape[1], seed=cfg.seed)
    log_path = out / "log.jsonl"
    conditioned = out / "conditioned.pt"
    if conditioned.is_file():
        model.plan_encoder.load_state_dict(load_checkpoint(conditioned, "planner-conditioned")["plan_encoder"])
    else:
        rows: list[str] = []
        train_conditioning(model, train, cfg.conditioning(), log=lambda row: rows.append(json.dumps(row)))
        atomic_save({"kind": "planner-conditioned", "plan_encoder": model.plan_encoder.state_dict()}, conditioned)
        atomic_write_text(log_path, "\n".join(rows) + "\n")
    planner = Planner(agent, plans, seed=cfg.seed)
    planner.plan_encoder.load_state_dict(model.plan_encoder.state_dict())
    head_rows: list[str] = []
    train_lists = _lists(model, train, alphas)
    units = train_plan_head(planner.head, train_lists, epochs=cfg.head_epochs, batch_size=cfg.head_batch_size,
                            lr=cfg.head_lr, seed=cfg.seed,
                            weights=(cfg.listwise_weight, cfg.score_weight, cfg.plan_weight),
                            log=lambda row: head_rows.append(json.dumps(row)))
    with log_path.open("a") as handle:
        handle.write("\n".join(head_rows) + "\n")
    test = split_tensors(agent, target_encoder, cfg.method, branches.split("test"), cfg.context, cfg.horizons)
    summary = {"train": decision_metrics(planner.head, train_lists),
               "test": decision_metrics(planner.head, _lists(model, test, alphas)),
               "score_units": dataclasses.asdict(units), "seconds": round(time.perf_counter() - start, 2)}
    meta = {"grid": grid.to_dict(), "replan_every": cfg.replan_every, "method": cfg.method, "seed": cfg.seed,
            "command": command, "stage1_run": str(run_dir), "deploy_sha256": file_sha256(run_dir / "deploy.pt"),
            "branches_sha256": branches.sha256, "world": branches.config.world, **_provenance()}
    atomic_write_text(out / "test_metrics.json", json.dumps(summary, indent=1) + "\n")
    planner.export(out / "planner.pt", meta)
    atomic_write_text(out / "manifest.json", json.dumps({**meta, "planner_sha256": file_sha256(out / "planner.pt"),
                                                         "files": list(PLANNER_FILES)}, indent=1) + "\n")
    return summary
