"""Training a receiver-local plan head on counterfactual branches (never on closed-loop outcomes).

Each (context, receiver) is one list: the receiver's features of all P plans ([Z_a, plan], the
frozen action-conditioned predictor's output) and the branch scores s(a) of that context. Losses,
per list, with tau the training split's mean within-context std of s (so the softmaxes see score
differences in their own units) and sigma its overall std:
    listwise   -sum_a softmax(s / tau)_a log softmax(s_hat / tau)_a                       weight 1
    regression mean_a ((s_hat_a - s_a) / sigma)^2                                         weight 0.25
    plan       class-balanced cross-entropy of softmax(s_hat / tau) on argmax_a s_a       weight 2.0
(class weights: 1 / frequency of each plan as the best one in the training lists, normalised to
mean 1 over the plans that occur). No term couples receivers: cross-receiver consistency has
weight zero.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch.nn import functional as F

from agents.planner import PlanHead


@dataclass
class PlanLists:
    """features [L, P, D] float32 and scores [L, P] float64 of L (context, receiver) lists."""

    features: torch.Tensor
    scores: torch.Tensor
    n_robots: torch.Tensor  # [L] swarm size of each list's context

    def __len__(self) -> int:
        return int(self.features.shape[0])


@dataclass(frozen=True)
class ScoreUnits:
    """tau (mean within-list std of s) and sigma (std of s) of the training lists."""

    tau: float
    sigma: float
    mean: float

    @classmethod
    def of(cls, scores: torch.Tensor) -> "ScoreUnits":
        within = float(scores.std(dim=1, unbiased=False).mean())
        overall = float(scores.std(unbiased=False))
        return cls(tau=max(within, 1e-6), sigma=max(overall, 1e-6), mean=float(scores.mean()))


def class_weights(scores: torch.Tensor) -> torch.Tensor:
    """[P]: 1 / frequency of each plan as the best of a list, mean 1 over the plans that occur."""
    best = torch.argmax(scores, dim=1)
    counts = torch.bincount(best, minlength=scores.shape[1]).double()
    weights = torch.where(counts > 0, 1.0 / counts.clamp_min(1.0), torch.zeros_like(counts))
    return weights / weights[counts > 0].mean()


def plan_losses(pred: torch.Tensor, scores: torch.Tensor, units: ScoreUnits, weights: torch.Tensor) -> dict:
    """pred, scores [B, P] -> the three losses (means over the batch) and their weighted total."""
    target = scores.to(pred.dtype)
    log_p = F.log_softmax(pred / units.tau, dim=1)  # [B, P]
    listwise = -(F.softmax(target / units.tau, dim=1) * log_p).sum(dim=1).mean()
    regression = (((pred - target) / units.sigma) ** 2).mean()
    best = torch.argmax(target, dim=1)  # [B]
    w = weights.to(pred.dtype)[best]  # [B]
    plan = (w * F.nll_loss(log_p, best, reduction="none")).sum() / w.sum().clamp_min(1e-12)
    return {"listwise": listwise, "regression": regression, "plan": plan}


def train_plan_head(head: PlanHead, lists: PlanLists, *, epochs: int, batch_size: int, lr: float, seed: int,
                    weights: tuple[float, float, float] = (1.0, 0.25, 2.0),
                    log: Callable[[dict], None] = lambda row: None) -> ScoreUnits:
    """Train ``head`` in place on ``lists``; returns the score units its losses used."""
    units = ScoreUnits.of(lists.scores)
    cw = class_weights(lists.scores)
    generator = torch.Generator().manual_seed(int(seed))
    optimiser = torch.optim.Adam(head.parameters(), lr=lr)
    # Start at the training mean: the regression term otherwise spends its first epochs on the level.
    with torch.no_grad():
        head.net[2].bias.fill_(units.mean)
    for epoch in range(epochs):
        order = torch.randperm(len(lists), generator=generator)
        sums = {"listwise": 0.0, "regression": 0.0, "plan": 0.0, "total": 0.0}
        batches = order.split(batch_size)
        for ids in batches:
            parts = plan_losses(head(lists.features[ids]), lists.scores[ids], units, cw)
            total = weights[0] * parts["listwise"] + weights[1] * parts["regression"] + weights[2] * parts["plan"]
            optimiser.zero_grad(set_to_none=True)
            total.backward()
            optimiser.step()
            for key, value in (*parts.items(), ("total", total)):
                sums[key] += float(value.detach())
        row = {"epoch": epoch, **{f"head_{k}": v / len(batches) for k, v in sums.items()}}
        if not np.isfinite(row["head_total"]):
            raise FloatingPointError(f"plan head loss is not finite at epoch {epoch}")
        log(row)
    return units


@torch.no_grad()
def decision_metrics(head: PlanHead, lists: PlanLists) -> dict:
    """How the head's choices fare on ``lists``: top-1 agreement with the best plan, mean regret of the
    chosen plan (in s), within-list Pearson of s_hat and s, overall and per swarm size."""
    pred = head(lists.features).double()  # [L, P]
    chosen = torch.argmax(pred, dim=1)
    best = torch.argmax(lists.scores, dim=1)
    regret = lists.scores.max(dim=1).values - lists.scores.gather(1, chosen[:, None])[:, 0]
    centred_p, centred_s = pred - pred.mean(1, keepdim=True), lists.scores - lists.scores.mean(1, keepdim=True)
    denom = centred_p.norm(dim=1) * centred_s.norm(dim=1)
    pearson = torch.where(denom > 0, (centred_p * centred_s).sum(1) / denom.clamp_min(1e-300), torch.nan)

    def summary(mask: torch.Tensor) -> dict:
        r = pearson[mask]
        return {"lists": int(mask.sum()), "top1": float((chosen[mask] == best[mask]).double().mean()),
                "regret": float(regret[mask].mean()),
                "pearson": float(r[~torch.isnan(r)].mean()) if (~torch.isnan(r)).any() else None}

    out = {"overall": summary(torch.ones(len(lists), dtype=torch.bool))}
    for n in sorted(set(lists.n_robots.tolist())):
        out[f"n{n}"] = summary(lists.n_robots == n)
    return out
