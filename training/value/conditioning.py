"""Training the plan encoder on counterfactual branches, each method by its own stage-1 objective.

The agent (encoder, GRU, predictor) is frozen. For branch (context, plan a) every receiver i
predicts Z_a = predictor(h_i + PlanEncoder(a)) and is trained as in stage 1: CS-JEPA against the
branch future's target tokens Z(t+h), Future-Recon against its raw field R(t+h) through a fresh
raw decoder; both add the receiver anchor (a fresh anchor head on h_i + PlanEncoder(a)) with the
stage-1 weight. Plan encoder, anchor head and decoder start from the run's seed, identically for
both methods; the ridge readout of u is fitted afterwards (``training.value.readout``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, ClassVar

import numpy as np
import torch

from agents import ActionConditionedAgent
from training.config import MAX_SEED, ConfigError, _Base
from training.heads import AnchorHead, RawDecoder
from training.objectives import ObjectiveConfig, stage1_loss
from training.value.branch_tensors import SizeGroupTensors


@dataclass(frozen=True)
class ValueConfig(_Base):
    """Conditioning and readout of one (method, seed) run of the value study."""

    stage: ClassVar[str] = "value"
    method: str = "cs-jepa"
    seed: int = 0
    epochs: int = 30
    batch_size: int = 64  # branches (context, plan) per step; every receiver of a branch is a row
    lr: float = 1e-3
    grad_clip: float = 1.0
    anchor_weight: float = 2.0  # the stage-1 weight, both methods
    ridge_alpha: float = 1e-3  # the paper's probe alpha, on standardised features
    context: int = 16
    horizons: tuple[int, ...] = (2, 4)

    def validate(self) -> None:
        for name in ("epochs", "batch_size", "context"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"seed must be an integer in 0..{MAX_SEED}, got {self.seed}")
        if not all(math.isfinite(getattr(self, n)) for n in ("lr", "grad_clip", "anchor_weight", "ridge_alpha")):
            raise ConfigError("lr, grad_clip, anchor_weight and ridge_alpha must be finite numbers")
        if not self.horizons or list(self.horizons) != sorted(set(self.horizons)) or self.horizons[0] < 1:
            raise ConfigError(f"horizons must be increasing positive integers, got {list(self.horizons)}")
        if self.method not in ("cs-jepa", "future-recon"):
            raise ConfigError(f"method must be cs-jepa or future-recon, got {self.method!r}")
        for name in ("lr", "ridge_alpha"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.grad_clip <= 0 or self.anchor_weight < 0:
            raise ConfigError("grad_clip must be > 0 and anchor_weight >= 0")


@dataclass
class ConditioningHeads:
    """The trainable parts: the plan encoder inside ``model`` plus the training-only heads."""

    model: ActionConditionedAgent
    anchor_head: AnchorHead
    raw_decoder: RawDecoder | None

    def parameters(self) -> list[torch.nn.Parameter]:
        parts = [self.model.plan_encoder, self.anchor_head] + ([self.raw_decoder] if self.raw_decoder else [])
        return [p for part in parts for p in part.parameters()]


def build_heads(model: ActionConditionedAgent, method: str, seed: int) -> ConditioningHeads:
    cfg = model.agent.cfg
    return ConditioningHeads(model, AnchorHead(cfg, seed=seed),
                             RawDecoder(cfg, seed=seed) if method == "future-recon" else None)


def batch_loss(heads: ConditioningHeads, group: SizeGroupTensors, context: torch.Tensor, plan: torch.Tensor,
               method: str, objective: ObjectiveConfig) -> dict[str, torch.Tensor]:
    """Loss of branches (context[b], plan[b]), b < B, of one size group."""
    h = group.h[context]  # [B, N, 64]
    alphas = group.alphas[plan].unsqueeze(1).expand(-1, h.shape[1], -1)  # [B, N, S]
    h_a = h + heads.model.plan_encoder(alphas)  # [B, N, 64]
    z_hat = heads.model.agent.predict_collective(h_a)  # [B, N, H, 17, 65]
    r_hat = heads.raw_decoder(z_hat) if heads.raw_decoder is not None else None
    return stage1_loss(method, z_hat=z_hat, target=group.target[context, plan], e_hat=heads.anchor_head(h_a),
                       e_future=group.e_future[context, plan], active_t=group.active_t[context],
                       active_future=group.active_future[context, plan], cfg=objective, r_hat=r_hat)


def _batches(groups: dict[int, SizeGroupTensors], batch_size: int,
             generator: torch.Generator) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
    """One epoch's batches: every (context, plan) of every size group once, shuffled, size-pure."""
    out = []
    for n, group in groups.items():
        order = torch.randperm(group.n_contexts * group.n_plans, generator=generator)  # [C * P]
        for chunk in order.split(batch_size):
            out.append((n, chunk // group.n_plans, chunk % group.n_plans))
    mix = torch.randperm(len(out), generator=generator).tolist()
    return [out[i] for i in mix]


def train_conditioning(model: ActionConditionedAgent, groups: dict[int, SizeGroupTensors], cfg: ValueConfig,
                       log: Callable[[dict], None] = lambda row: None) -> ConditioningHeads:
    """Train the plan encoder (and the training-only heads) for ``cfg.epochs``; the agent stays frozen."""
    torch.manual_seed(cfg.seed)  # nothing below draws from the global RNG; a guard for torch internals
    heads = build_heads(model, cfg.method, cfg.seed)
    objective = ObjectiveConfig(anchor_weight=cfg.anchor_weight)
    optimiser = torch.optim.Adam(heads.parameters(), lr=cfg.lr)
    generator = torch.Generator().manual_seed(cfg.seed)
    for epoch in range(cfg.epochs):
        sums = {"total": 0.0, "target": 0.0, "anchor": 0.0}
        batches = _batches(groups, cfg.batch_size, generator)
        for n, context, plan in batches:
            losses = batch_loss(heads, groups[n], context, plan, cfg.method, objective)
            optimiser.zero_grad(set_to_none=True)
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(heads.parameters(), cfg.grad_clip)
            optimiser.step()
            for key in sums:
                sums[key] += float(losses[key].detach())
        row = {"epoch": epoch, **{f"train_{k}": v / max(len(batches), 1) for k, v in sums.items()}}
        if not np.isfinite(row["train_total"]):
            raise FloatingPointError(f"value conditioning loss is not finite at epoch {epoch}")
        log(row)
    return heads
