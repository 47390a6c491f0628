"""Stage 0: mean-target JEPA pretraining of the local encoder on unlabelled train episodes.

The online branch (local encoder + GRU backbone with the masked neighbour mean, unrolled over a
16-frame window exactly like stage 1, + a training-only ``MeanTargetHead``) predicts, for every
receiver active at t and each horizon h, the active-set mean of the EMA *target* encoder's
embeddings of o_{t+h}. Labels are never read.

Collapse guard (see ``training.collapse``): (1) the target is an EMA copy of the online encoder
with a stop-gradient (I-JEPA / BYOL), momentum cosine-annealed ``ema_start -> ema_end`` over all
steps; (2) a VICReg-style variance hinge keeps each online embedding dimension's std above
``variance_floor`` (weight ``variance_weight``) and the VICReg covariance term decorrelates the
dimensions (``covariance_weight``), against complete and dimensional collapse; (3) per epoch the log records the mean
per-dimension std and the effective rank of online and target embeddings on the model-selection
split, so a collapse (std -> 0, rank -> 1) is visible.

Files: ``RUN/stage0.pt`` (kind "stage0": context + target encoder, from the last epoch),
``RUN/stage0_last.pt`` (resume state), ``RUN/stage0_log.jsonl``, ``RUN/stage0_config.json``.
"""

from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from agents import Agent, AgentConfig, unroll_window_embedded
from training.checkpointing import (
    atomic_save,
    atomic_write_text,
    capture_rng_state,
    seed_global_rngs,
    warn_on_thread_change,
    check_finite_loss,
    check_resume_compatible,
    guard_run_outputs,
    kill_point,
    load_resume_state,
    prepare_run_dir,
    restore_training_state,
    train_pass,
    write_log,
)
from training.collapse import collapse_metrics, ema_update, variance_hinge
from training.config import ConfigError, Stage0Config, Stage1Config, config_to_dict
from training.heads import MeanTargetHead
from training.objectives import mean_target_loss
from training.selection import evaluate_split_loss
from training.vector_math import warm_up_vector_math
from training.windows import WindowSet, build_window_set, split_episodes, window_end_frames

STAGE0_FILE, RESUME_FILE, LOG_FILE, CONFIG_FILE = "stage0.pt", "stage0_last.pt", "stage0_log.jsonl", "stage0_config.json"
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
    """Cosine schedule of the EMA momentum: ``ema_start`` at step 0 -> ``ema_end`` at the end."""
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


def check_split_windows(dataset, cfg: Stage0Config | Stage1Config) -> None:
    """Refuse up front a dataset / config that leaves ``train`` or ``model_selection`` without windows.

    Both splits must exist (DatasetError otherwise) and hold at least one window of
    ``cfg.context`` frames + ``max(cfg.horizons)``; zero windows would only fail after the run
    folder is written. Cheap: episodes are memory-mapped, nothing is computed."""
    horizon = max(cfg.horizons)
    for name, limit in (("train", cfg.max_train_episodes), ("model_selection", cfg.max_selection_episodes)):
        frames = [episode.n_steps for episode in split_episodes(dataset.split(name), limit)]
        if not frames:
            raise ConfigError(f"split {name} of {dataset.root} has no episodes; nothing to train on")
        if sum(len(window_end_frames(t, cfg.context, horizon)) for t in frames) == 0:
            raise ConfigError(
                f"no {name} windows: context {cfg.context} + horizon {horizon} needs episodes of at least "
                f"{cfg.context + horizon} frames, but the {name} episodes of {dataset.root} have {max(frames)}"
            )


def train_stage0(cfg: Stage0Config, dataset, out_dir: str | Path, *, progress: bool = True,
                 agent_cfg: AgentConfig | None = None) -> Stage0Result:
    """Train (or resume, or confirm finished) stage 0 into ``out_dir``/stage0.pt."""
    run = Path(out_dir)
    agent_cfg = agent_cfg or AgentConfig(horizons=tuple(cfg.horizons))
    sha = dataset.manifest_sha256
    identity = {**config_to_dict(cfg), "agent_config": agent_cfg.to_dict()}
    final_path, last_path = run / STAGE0_FILE, run / RESUME_FILE
    guard_run_outputs(run, (STAGE0_FILE, LOG_FILE, CONFIG_FILE), RESUME_FILE, CONFIG_FILE,
                      {"config": config_to_dict(cfg), "dataset_manifest_sha256": sha,
                       "agent_config": agent_cfg.to_dict()})
    resume = load_resume_state(last_path, "stage0-epoch") if last_path.exists() else None
    if resume is not None:
        check_resume_compatible(resume, identity, sha, last_path)
        if resume["epoch"] + 1 >= cfg.epochs and final_path.exists():
            return Stage0Result(run, final_path, 0, f"{run}: stage 0 already finished ({cfg.epochs} epochs); "
                                                     f"nothing to do -> {final_path}")
    check_split_windows(dataset, cfg)
    warm_up_vector_math()  # before any multi-threaded op: bitwise-repeatable runs
    seed_global_rngs(cfg.seed)
    model = Stage0Model(agent_cfg, cfg.seed)
    optimizer = torch.optim.Adam(model.online_parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    records: list[dict[str, Any]] = []
    start_epoch = 0
    if resume is not None:
        restore_training_state(model, optimizer, resume, last_path)
        records, start_epoch = list(resume["log"]), int(resume["epoch"]) + 1
        warn_on_thread_change(resume, last_path)
    prepare_run_dir(run)
    atomic_write_text(json.dumps({"config": config_to_dict(cfg), "dataset_manifest_sha256": sha,
                                  "agent_config": agent_cfg.to_dict()}, indent=2) + "\n", run / CONFIG_FILE)
    write_log(run / LOG_FILE, records)

    started = time.perf_counter()
    train = build_window_set(split_episodes(dataset.split("train"), cfg.max_train_episodes), _observations,
                             cfg.context, cfg.horizons)
    select = build_window_set(split_episodes(dataset.split("model_selection"), cfg.max_selection_episodes),
                              _observations, cfg.context, cfg.horizons)
    steps_per_epoch = len(train.batches(cfg.batch_size, cfg.seed, 0))
    total_steps = steps_per_epoch * cfg.epochs
    kill_at = kill_point()
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.perf_counter()
        model.train()

        def train_step(index: int, n_robots: int, ids: np.ndarray) -> dict[str, float]:
            losses = batch_losses(model, train, n_robots, ids, cfg)
            check_finite_loss(float(losses["total"].detach()), epoch, f"train batch {index}")
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            nn.utils.clip_grad_norm_(model.online_parameters(), cfg.grad_clip)
            optimizer.step()
            ema_update(model.target_encoder, model.agent.encoder,
                       ema_decay_at(cfg, epoch * steps_per_epoch + index + 1, total_steps))
            return {name: float(value.detach()) for name, value in losses.items()}

        sums = train_pass(train.batches(cfg.batch_size, cfg.seed, epoch), train_step, epoch=epoch, kill_at=kill_at,
                          description=f"stage0 epoch {epoch + 1}/{cfg.epochs}", progress=progress)
        model.eval()
        sel = evaluate_split_loss(lambda n, ids: batch_losses(model, select, n, ids, cfg),
                                  select.ordered_batches(cfg.batch_size))
        check_finite_loss(sel["total"], epoch, "model-selection loss")
        records.append({
            "epoch": epoch,
            "train_loss": sums["total"] / train.n_windows,
            "train_mean_target": sums["mean_target"] / train.n_windows,
            "train_variance_hinge": sums["variance"] / train.n_windows,
            "train_covariance": sums["covariance"] / train.n_windows,
            "selection_loss": sel["total"],
            "selection_mean_target": sel["mean_target"],
            **_collapse_record(model, select),
            "windows": train.n_windows,
            "threads": torch.get_num_threads(),
            "seconds": round(time.perf_counter() - t0, 3),
        })
        atomic_save({"kind": "stage0-epoch", "config": identity, "dataset_manifest_sha256": sha, "epoch": epoch,
                     "state": {"model": model.state_dict(), "optimizer": optimizer.state_dict()},
                     "log": records, "rng": capture_rng_state(), "threads": torch.get_num_threads()}, last_path)
        write_log(run / LOG_FILE, records)

    atomic_save({
        "kind": "stage0",
        "config": config_to_dict(cfg),
        "dataset_manifest_sha256": sha,
        "agent_config": agent_cfg.to_dict(),
        "epoch": cfg.epochs - 1,
        "collapse": {k: v for k, v in records[-1].items() if "std" in k or "rank" in k},
        "state": {"context_encoder": model.agent.encoder.state_dict(),
                  "target_encoder": model.target_encoder.state_dict()},
    }, final_path)
    last = records[-1]
    summary = (f"{run}: stage0 seed {cfg.seed}: {cfg.epochs - start_epoch} epoch(s) run, final train loss "
               f"{last['train_loss']:.5f}, selection loss {last['selection_loss']:.5f}, online std "
               f"{last['online_std']:.3f}, effective rank {last['online_effective_rank']:.1f}/"
               f"{agent_cfg.latent}, {time.perf_counter() - started:.1f}s -> {final_path}")
    return Stage0Result(run, final_path, cfg.epochs - start_epoch, summary)


__all__ = ["Stage0Model", "Stage0Result", "train_stage0", "check_split_windows", "ema_decay_at", "batch_losses",
           "covariance_penalty", "STAGE0_FILE", "RESUME_FILE", "LOG_FILE", "CONFIG_FILE"]
