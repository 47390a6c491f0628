"""Stage 0: mean-target JEPA pretraining of the local encoder on unlabelled train episodes.

The online branch (local encoder + GRU backbone with the masked neighbour mean, unrolled over a
16-frame window exactly like stage 1, + a training-only ``MeanTargetHead``) predicts, for every
receiver active at t and each horizon h, the active-set mean of the EMA *target* encoder's
embeddings of o_{t+h}. Labels are never read.

Collapse guard (see ``training.collapse``): (1) the target is an EMA copy of the online encoder
with a stop-gradient (I-JEPA / BYOL), momentum cosine-annealed ``ema_start -> ema_end`` over the steps of
``epochs`` (the cap, whenever the run stops); (2) a VICReg-style variance hinge keeps each online embedding dimension's std above
``variance_floor`` (weight ``variance_weight``; floor 0 turns the hinge off) and the VICReg covariance term decorrelates the
dimensions (``covariance_weight``), against complete and dimensional collapse; (3) per epoch the log records the mean
per-dimension std and the effective rank of online and target embeddings on the model-selection
split, so a collapse (std -> 0, rank -> 1) is visible, with the mass recovery figures of
``training.mass_probe``.

Schedule: at most ``epochs`` epochs; with ``patience`` > 0 the run stops on a plateau of the
selection loss (``training.plateau``). ``keep_epoch`` "best" exports the lowest-selection-loss
epoch, "last" the last one.

Files: ``RUN/stage0.pt`` (kind "stage0": context + target encoder of the kept epoch, its criteria,
the stopping reason and the per-epoch log), ``RUN/stage0_best.pt`` (the best epoch so far, "best"
only), ``RUN/stage0_last.pt`` (resume state), ``RUN/stage0_log.jsonl``, ``RUN/stage0_config.json``.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from agents import Agent, AgentConfig, unroll_window_embedded
from training.checkpointing import CheckpointError, atomic_save, check_finite_loss, load_checkpoint
from training.collapse import collapse_metrics, ema_update, variance_hinge
from training.config import Stage0Config, config_to_dict
from training.heads import MeanTargetHead
from training.mass_probe import mass_record
from training.objectives import mean_target_loss
from training.plateau import plateau_state, stop_reason
from training.resumable_trainer import ResumableTrainer, RunFiles
from training.selection import SelectionState, evaluate_split_loss
from training.windows import WindowSet, build_window_set, split_episodes

STAGE0_FILE, RESUME_FILE, LOG_FILE, CONFIG_FILE = "stage0.pt", "stage0_last.pt", "stage0_log.jsonl", "stage0_config.json"
BEST_FILE = "stage0_best.pt"
_COLLAPSE_ROWS = 20_000  # active robot-frames of the selection split used for the collapse metric


class Stage0Model(nn.Module):
    """Online agent (encoder + GRU used; predictor untouched), mean-target head, EMA target encoder."""

    def __init__(self, agent_cfg: AgentConfig, seed: int) -> None:
        super().__init__()
        self.agent = Agent(agent_cfg, seed=seed)
        self.head = MeanTargetHead(agent_cfg, seed=seed)
        self.target_encoder = copy.deepcopy(self.agent.encoder)  # EMA copy, starts equal
        self.target_encoder.requires_grad_(False)

    def online_parameters(self) -> list[nn.Parameter]:
        """Encoder + GRU + head: what stage 0 optimises."""
        return [*self.agent.encoder.parameters(), *self.agent.memory.parameters(), *self.head.parameters()]


@dataclass
class Stage0Result:
    """Outcome of ``train_stage0`` (``summary`` is what the CLI prints)."""

    run_dir: Path
    checkpoint: Path
    epochs_run: int
    summary: str


def ema_decay_at(cfg: Stage0Config, step: int, total_steps: int) -> float:
    """Cosine schedule of the EMA momentum: ``ema_start`` at step 0 -> ``ema_end`` at
    ``total_steps`` (the steps of ``cfg.epochs``, the cap: an early stop does not change it)."""
    progress = min(1.0, step / max(1, total_steps))
    return cfg.ema_end - (cfg.ema_end - cfg.ema_start) * 0.5 * (1.0 + math.cos(math.pi * progress))


def covariance_penalty(emb: torch.Tensor) -> torch.Tensor:
    """VICReg covariance term: emb[M, D] -> sum of squared off-diagonal covariances / D (0 if M < 2).

    Local to stage 0 (``training.collapse`` provides the variance hinge only): it decorrelates the
    embedding dimensions so the std hinge cannot be met by one scaled-up direction.
    """
    if emb.shape[0] < 2:
        return emb.sum() * 0.0
    centred = emb - emb.mean(dim=0)  # [M, D]
    cov = centred.t() @ centred / (emb.shape[0] - 1)  # [D, D]
    off_diagonal = cov - torch.diag(torch.diagonal(cov))
    return (off_diagonal * off_diagonal).sum() / emb.shape[1]


def _observations(episode, obs: np.ndarray) -> dict[str, np.ndarray]:
    return {"obs": obs}  # [T, N, 10]; stage 0 trains the encoder, so nothing else is frozen


def batch_losses(model: Stage0Model, windows: WindowSet, n_robots: int, ids: np.ndarray,
                 cfg: Stage0Config) -> dict[str, torch.Tensor]:
    """Mean-target loss + variance hinge of one size-homogeneous batch of windows."""
    group = windows.groups[n_robots]
    episode, end = group.window_episode[ids], group.window_end[ids]  # [B], [B]
    obs_ctx = group.context("obs", episode, end, cfg.context)  # [B, C, N, 10]
    active_ctx = group.context("active", episode, end, cfg.context)  # [B, C, N]
    adj_ctx = group.context("adjacency", episode, end, cfg.context)  # [B, C, N, N]
    obs_future = group.future("obs", episode, end, cfg.horizons)  # [B, H, N, 10]
    active_future = group.future("active", episode, end, cfg.horizons).transpose(1, 2)  # [B, N, H]
    e_ctx = model.agent.encode(obs_ctx)  # [B, C, N, 64]
    h = unroll_window_embedded(model.agent, e_ctx, active_ctx, adj_ctx)  # [B, N, 64]
    pred = model.head(h)  # [B, N, H, 64]
    with torch.no_grad():
        target_emb = model.target_encoder(obs_future).transpose(1, 2)  # [B, N, H, 64]
    jepa = mean_target_loss(pred, target_emb, active_ctx[:, -1], active_future)
    e_active = e_ctx[active_ctx]  # e of the active robot-frames [M, 64]
    hinge = variance_hinge(e_active, floor=cfg.variance_floor)
    covariance = covariance_penalty(e_active)
    total = jepa + cfg.variance_weight * hinge + cfg.covariance_weight * covariance
    return {"total": total, "mean_target": jepa, "variance": hinge, "covariance": covariance}


@torch.no_grad()
def _collapse_record(model: Stage0Model, windows: WindowSet) -> dict[str, float]:
    """Collapse metrics of online and target embeddings over active robot-frames of a split."""
    rows = []
    for n in sorted(windows.groups):
        group = windows.groups[n]
        rows.append(group.arrays["obs"][group.arrays["active"]])  # [M_n, 10]
    obs = torch.cat(rows)[:_COLLAPSE_ROWS]  # [M, 10]
    online = collapse_metrics(model.agent.encode(obs))
    target = collapse_metrics(model.target_encoder(obs))
    return {"online_std": online["std_mean"], "online_effective_rank": online["effective_rank"],
            "target_std": target["std_mean"], "target_effective_rank": target["effective_rank"]}


class Stage0Trainer(ResumableTrainer):
    """Stage 0 in the shared run skeleton: EMA target update per step, criteria per epoch, early
    stop on a selection-loss plateau, the best (or last) epoch exported."""

    files = RunFiles(resume=RESUME_FILE, log=LOG_FILE, config=CONFIG_FILE, deployed=STAGE0_FILE,
                     outputs=(STAGE0_FILE, BEST_FILE, LOG_FILE, CONFIG_FILE))
    resume_kind = "stage0-epoch"
    progress_label = "stage0"
    later_fields = Stage0Config.later_fields  # a resume file from before them resumes as it was

    def __init__(self, cfg: Stage0Config, dataset, out_dir: str | Path, *, progress: bool,
                 agent_cfg: AgentConfig) -> None:
        super().__init__(cfg, dataset, out_dir, progress=progress)
        self.agent_cfg = agent_cfg
        self.keeps_best = cfg.keep_epoch == "best"  # "last" runs keep no selection state, as before

    def run_identity(self) -> dict[str, Any]:
        return {"config": config_to_dict(self.cfg), "dataset_manifest_sha256": self.manifest_sha256,
                "agent_config": self.agent_cfg.to_dict()}

    def identity(self) -> dict[str, Any]:
        return {**config_to_dict(self.cfg), "agent_config": self.agent_cfg.to_dict()}

    def config_record(self) -> dict[str, Any]:
        return self.run_identity()

    def build(self) -> tuple[Stage0Model, torch.optim.Optimizer]:
        model = Stage0Model(self.agent_cfg, self.cfg.seed)
        return model, torch.optim.Adam(model.online_parameters(), lr=self.cfg.lr, weight_decay=self.cfg.weight_decay)

    def build_windows(self) -> tuple[WindowSet, WindowSet]:
        cfg = self.cfg
        train = build_window_set(split_episodes(self.dataset.split("train"), cfg.max_train_episodes),
                                 _observations, cfg.context, cfg.horizons)
        select = build_window_set(split_episodes(self.dataset.split("model_selection"), cfg.max_selection_episodes),
                                  _observations, cfg.context, cfg.horizons)
        self.steps_per_epoch = len(train.batches(cfg.batch_size, cfg.seed, 0))  # the EMA schedule's step count
        return train, select

    def train_step(self, epoch: int, index: int, n_robots: int, ids: np.ndarray) -> dict[str, float]:
        cfg, model, optimizer = self.cfg, self.model, self.optimizer
        losses = batch_losses(model, self.train_windows, n_robots, ids, cfg)
        check_finite_loss(float(losses["total"].detach()), epoch, f"train batch {index}")
        optimizer.zero_grad(set_to_none=True)
        losses["total"].backward()
        nn.utils.clip_grad_norm_(model.online_parameters(), cfg.grad_clip)
        optimizer.step()
        ema_update(model.target_encoder, model.agent.encoder,
                   ema_decay_at(cfg, epoch * self.steps_per_epoch + index + 1, self.steps_per_epoch * cfg.epochs))
        return {name: float(value.detach()) for name, value in losses.items()}

    def selection_pass(self) -> dict[str, float]:
        def selection_batch(n_robots: int, ids: np.ndarray) -> dict[str, torch.Tensor]:
            return batch_losses(self.model, self.select_windows, n_robots, ids, self.cfg)

        return evaluate_split_loss(selection_batch, self.select_windows.ordered_batches(self.cfg.batch_size))

    def epoch_record(self, epoch: int, train_means: dict[str, float],
                     selection: dict[str, float]) -> dict[str, Any]:
        """Train and selection losses, the collapse metrics and mass figures of the selection split."""
        return {
            "train_loss": train_means["total"],
            "train_mean_target": train_means["mean_target"],
            "train_variance_hinge": train_means["variance"],
            "train_covariance": train_means["covariance"],
            "selection_loss": selection["total"],
            "selection_mean_target": selection["mean_target"],
            "selection_variance_hinge": selection["variance"],
            **_collapse_record(self.model, self.select_windows),
            **mass_record(self.model.target_encoder, self.select_windows),
        }

    def stopped_early(self, records: list[dict[str, Any]]) -> bool:
        return self._stop_reason(records) == "plateau"

    def _stop_reason(self, records: list[dict[str, Any]]) -> str | None:
        cfg = self.cfg
        return stop_reason([r["selection_loss"] for r in records], cfg.epochs, cfg.patience, cfg.min_delta)

    def _payload(self, epoch: int, record: dict[str, Any]) -> dict[str, Any]:
        """The stage0.pt contents for the current weights, trained through ``epoch``."""
        return {
            "kind": "stage0",
            "config": config_to_dict(self.cfg),
            "dataset_manifest_sha256": self.manifest_sha256,
            "agent_config": self.agent_cfg.to_dict(),
            "epoch": epoch,
            "collapse": {k: v for k, v in record.items() if "std" in k or "rank" in k},
            "criteria": {k: v for k, v in record.items() if k not in ("windows", "threads", "seconds")},
            "state": {"context_encoder": self.model.agent.encoder.state_dict(),
                      "target_encoder": self.model.target_encoder.state_dict()},
        }

    def save_best(self, epoch: int, record: dict[str, Any]) -> None:
        atomic_save(self._payload(epoch, record), self.path(BEST_FILE))

    def export(self, records: list[dict[str, Any]], selection: SelectionState | None) -> None:
        if selection is not None:  # keep_epoch "best": the epoch save_best last wrote
            payload = load_checkpoint(self.path(BEST_FILE), "stage0")
            if payload.get("epoch") != selection.best_epoch:
                raise CheckpointError(f"{self.path(BEST_FILE)} holds epoch {payload.get('epoch')}, the run "
                                      f"selected {selection.best_epoch}: use a new --out")
        else:
            payload = self._payload(len(records) - 1, records[-1])
        payload["stopping"] = {"reason": self._stop_reason(records) or "max_epochs", "epochs_run": len(records),
                               "max_epochs": self.cfg.epochs, "kept_epoch": payload["epoch"],
                               "keep_epoch": self.cfg.keep_epoch,
                               "best_epoch": plateau_state([r["selection_loss"] for r in records],
                                                           self.cfg.min_delta).best_epoch}
        payload["log"] = records
        atomic_save(payload, self.path(STAGE0_FILE))


def train_stage0(cfg: Stage0Config, dataset, out_dir: str | Path, *, progress: bool = True,
                 agent_cfg: AgentConfig | None = None) -> Stage0Result:
    """Train (or resume, or confirm finished) stage 0 into ``out_dir``/stage0.pt."""
    agent_cfg = agent_cfg or AgentConfig(horizons=tuple(cfg.horizons))
    outcome = Stage0Trainer(cfg, dataset, out_dir, progress=progress, agent_cfg=agent_cfg).run()
    run, final_path = outcome.run_dir, outcome.run_dir / STAGE0_FILE
    if outcome.already_finished:
        return Stage0Result(run, final_path, 0, f"{run}: stage 0 already finished ({len(outcome.records)} "
                                                 f"epochs); nothing to do -> {final_path}")
    last = outcome.records[-1]
    kept = outcome.selection.best_epoch if outcome.selection is not None else len(outcome.records) - 1
    reason = stop_reason([r["selection_loss"] for r in outcome.records], cfg.epochs, cfg.patience, cfg.min_delta)
    summary = (f"{run}: stage0 seed {cfg.seed}: {outcome.epochs_run} epoch(s) run ({reason or 'max_epochs'} "
               f"after {len(outcome.records)}), kept epoch {kept} (selection loss "
               f"{outcome.records[kept]['selection_loss']:.5f}), final train loss {last['train_loss']:.5f}, online std "
               f"{last['online_std']:.3f}, effective rank {last['online_effective_rank']:.1f}/"
               f"{agent_cfg.latent}, {time.perf_counter() - outcome.started:.1f}s -> {final_path}")
    return Stage0Result(run, final_path, outcome.epochs_run, summary)


__all__ = ["Stage0Model", "Stage0Result", "Stage0Trainer", "train_stage0", "ema_decay_at", "batch_losses",
           "covariance_penalty", "STAGE0_FILE", "BEST_FILE", "RESUME_FILE", "LOG_FILE", "CONFIG_FILE"]
