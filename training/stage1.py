"""Stage 1: CS-JEPA or Future-Recon on top of the frozen stage-0 encoders (paper schedule).

Run layout (docs/contracts.md): ``RUN/last.pt`` (resume state after every completed epoch),
``RUN/best.pt`` (the selected epoch), ``RUN/deploy.pt`` (``agent.export`` of the selected epoch),
``RUN/log.jsonl`` (one record per epoch), ``RUN/config.json`` (resolved config + identities).

* Initialisation: ``agents.init_shared_state(agent_cfg, seed)`` for the deployed modules and
  seed-derived anchor head — bitwise identical for both methods; the stage-0 context encoder
  then replaces the (frozen) local encoder, and the stage-0 target encoder builds the targets.
* Frozen parts are precomputed once per episode (``training.windows``); a step gathers
  ``(episode, t)`` slices and unrolls only the trainable GRU + predictor (+ heads).
* Optimiser: ``torch.optim.Adam`` with coupled (L2) weight decay — what "Adam + weight decay"
  means in PyTorch — set per epoch from the cosine schedule 1e-7 -> 1e-6; gradient-norm clip 1.0.
* Selection: the epoch with the lowest self-supervised loss on ``model_selection`` (no labels).
"""

from __future__ import annotations

import contextlib
import hashlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ContextManager, Iterator

import numpy as np
import torch
from torch import nn

from agents import Agent, AgentConfig, init_shared_state, unroll_window_embedded
from agents.unroll import unroll_window_embedded_reference
from agents.encoder import LocalEncoder
from swarm_common.one_line import one_line
from training.checkpointing import (
    CheckpointError,
    atomic_save,
    check_finite_loss,
    file_sha256,
    load_checkpoint,
)
from training.config import ConfigError, Stage1Config, config_to_dict
from training.heads import AnchorHead, RawDecoder
from training.fused_target_loss import fused_target_loss
from training.data_parallel import ShardedBatches
from training.precision import check_matmul_precision, matmul_precision
from training.objectives import LossNormalisers, ObjectiveConfig, anchor_loss, loss_normalisers, stage1_loss
from training.resumable_trainer import ResumableTrainer, RunFiles
from training.selection import SelectionState, evaluate_split_loss
from training.tokenizer import raw_field, tokenize
from training.windows import WindowSet, build_window_set, split_episodes


class Stage1Model(nn.Module):
    """Deployed agent (frozen encoder) + training-only heads of one method."""

    def __init__(self, agent_cfg: AgentConfig, method: str, seed: int) -> None:
        super().__init__()
        self.method = method
        self.agent = Agent(agent_cfg)
        self.agent.load_state_dict(init_shared_state(agent_cfg, seed))
        self.anchor_head = AnchorHead(agent_cfg, seed=seed)
        self.raw_decoder = RawDecoder(agent_cfg, seed=seed) if method == "future-recon" else None

    def trainable_parameters(self) -> list[nn.Parameter]:
        """GRU + predictor + anchor head (+ raw decoder); the encoder stays frozen."""
        return [p for p in self.parameters() if p.requires_grad]

    def freeze_encoder(self, encoder_state: dict[str, torch.Tensor]) -> None:
        """Load the stage-0 context encoder into the agent and freeze it."""
        self.agent.encoder.load_state_dict(encoder_state)
        for param in self.agent.encoder.parameters():
            param.requires_grad_(False)


@dataclass
class Stage1Result:
    """Outcome of ``train_stage1`` (``summary`` is what the CLI prints)."""

    run_dir: Path
    best_epoch: int
    best_loss: float
    epochs_run: int
    summary: str


def load_stage0(path: str | Path) -> dict[str, Any]:
    """Read a stage-0 checkpoint (kind "stage0"), one-line ``CheckpointError`` otherwise."""
    data = load_checkpoint(path, "stage0")
    state = data.get("state")
    if (not isinstance(state, dict) or not isinstance(state.get("context_encoder"), dict)
            or not isinstance(state.get("target_encoder"), dict) or "agent_config" not in data):
        raise CheckpointError(f"{path} lacks the context/target encoders of a stage-0 checkpoint")
    return data


def _stage0_agent_config(stage0: dict[str, Any], path: str | Path) -> AgentConfig:
    """The agent config a stage-0 checkpoint records (one-line CheckpointError if unusable)."""
    try:
        return AgentConfig.from_dict(stage0["agent_config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad agent_config in the stage-0 checkpoint ({one_line(exc, limit=160)})") from None


def _load_stage0_encoders(model: "Stage1Model", target_encoder: LocalEncoder, stage0: dict[str, Any],
                          path: str | Path) -> None:
    """Load the stage-0 encoders into ``model`` (frozen) and ``target_encoder``.

    Tensors that are empty, mis-shaped or non-finite are one CheckpointError line instead of a
    load_state_dict traceback (or a NaN run)."""
    for part in ("context_encoder", "target_encoder"):
        if not all(torch.is_tensor(t) and (not t.is_floating_point() or bool(torch.isfinite(t).all()))
                   for t in stage0["state"][part].values()):
            raise CheckpointError(f"{path}: the stage-0 {part} holds non-tensor or non-finite weights")
    try:
        model.freeze_encoder(stage0["state"]["context_encoder"])
        target_encoder.load_state_dict(stage0["state"]["target_encoder"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: the stage-0 encoders do not match its agent config ({one_line(exc, limit=160)})") from None


def _episode_arrays(encoder: LocalEncoder, target_encoder: LocalEncoder, method: str):
    """Per-episode precompute: frozen e, and Z (cs-jepa) or the raw field R (future-recon)."""

    @torch.no_grad()
    def compute(episode, obs_np: np.ndarray) -> dict[str, np.ndarray]:
        obs = torch.from_numpy(obs_np)  # [T, N, 10]
        active = torch.from_numpy(np.array(episode.active, dtype=bool))  # [T, N]
        pos = obs[..., 0:2]  # [T, N, 2]
        e = encoder(obs)  # [T, N, 64]
        if method == "cs-jepa":
            target = tokenize(target_encoder(obs), pos, active)  # [T, 17, 65]
        else:
            target = raw_field(obs[..., 0:6], pos, active)  # [T, 17, 7]
        return {"e": e.numpy(), "target": target.numpy()}

    return compute


def batch_normalisers(windows: WindowSet, n_robots: int, ids: np.ndarray) -> LossNormalisers:
    """M_Z and M_e of the batch ``ids`` (what each of its shards must be normalised by)."""
    group = windows.groups[n_robots]
    episode, end = group.window_episode[ids], group.window_end[ids]  # [B], [B]
    active_t = group.context("active", episode, end, 1)[:, -1]  # [B, N]
    active_future = group.future("active", episode, end, windows.horizons).transpose(1, 2)  # [B, N, H]
    return loss_normalisers(active_t, active_future)


def batch_losses(model: Stage1Model, windows: WindowSet, n_robots: int, ids: np.ndarray,
                 objective: ObjectiveConfig, *, fused: bool = True,
                 normalisers: LossNormalisers | None = None) -> dict[str, torch.Tensor]:
    """Self-supervised losses of one size-homogeneous batch of windows.

    ``fused`` uses the hand-fused window unroll (``agents.window_unroll``) and computes the target
    term with ``training.fused_target_loss`` (same values and gradients, a fraction of the memory
    traffic); ``fused=False`` is the plain autograd reference (per-frame unroll, then the target
    term through ``agent.predict_collective``), which the tests and the FLOP count use. The
    agreement ablation needs Z_hat and takes the reference target path. ``normalisers`` (from
    ``batch_normalisers`` of a whole batch) make these the losses of one shard of that batch.
    """
    group = windows.groups[n_robots]
    episode, end = group.window_episode[ids], group.window_end[ids]  # [B], [B]
    context, horizons = windows.context_frames, windows.horizons
    e_ctx = group.context("e", episode, end, context)  # [B, C, N, 64]
    active_ctx = group.context("active", episode, end, context)  # [B, C, N]
    adj_ctx = group.context("adjacency", episode, end, context)  # [B, C, N, N]
    target = group.future("target", episode, end, horizons)  # [B, H, 17, D]
    e_future = group.future("e", episode, end, horizons).transpose(1, 2)  # [B, N, H, 64]
    active_future = group.future("active", episode, end, horizons).transpose(1, 2)  # [B, N, H]
    active_t = active_ctx[:, -1]  # [B, N]
    unroll = unroll_window_embedded if fused else unroll_window_embedded_reference
    h = unroll(model.agent, e_ctx, active_ctx, adj_ctx)  # [B, N, 64]
    e_hat = model.anchor_head(h)  # [B, N, H, 64]
    if fused and objective.agreement_weight == 0.0:
        target_term = fused_target_loss(model.agent.predictor, h, target, active_t, model.raw_decoder, normalisers)
        anchor_term = anchor_loss(e_hat, e_future, active_t, active_future, normalisers)
        return {"total": target_term + objective.anchor_weight * anchor_term, "target": target_term,
                "anchor": anchor_term, "agreement": torch.zeros((), dtype=target_term.dtype)}
    z_hat = model.agent.predict_collective(h)  # [B, N, H, 17, 65]
    r_hat = model.raw_decoder(z_hat) if model.raw_decoder is not None else None  # [B, N, H, 17, 7]
    return stage1_loss(
        model.method, z_hat=z_hat, target=target, e_hat=e_hat, e_future=e_future,
        active_t=active_t, active_future=active_future, cfg=objective, r_hat=r_hat, normalisers=normalisers,
    )


def batch_gradients(model: Stage1Model, windows: WindowSet, n_robots: int, ids: np.ndarray,
                    objective: ObjectiveConfig, shards: ShardedBatches) -> dict[str, float]:
    """One training batch: set the trainable parameters' ``.grad`` to the gradient of its total loss,
    computed by ``shards`` side by side (data-parallel); returns its loss components."""
    normalisers = batch_normalisers(windows, n_robots, ids)
    return shards.gradients(
        lambda part: batch_losses(model, windows, n_robots, part, objective, normalisers=normalisers),
        ids, model.trainable_parameters())


class Stage1Trainer(ResumableTrainer):
    """Stage 1 in the shared run skeleton: frozen stage-0 encoders, data-parallel batches, the
    epoch of the lowest model-selection loss kept in best.pt and exported to deploy.pt."""

    files = RunFiles(resume="last.pt", log="log.jsonl", config="config.json", deployed="deploy.pt",
                     outputs=("config.json", "log.jsonl", "best.pt", "deploy.pt"))
    resume_kind = "stage1-epoch"
    keeps_best = True
    later_fields = {"matmul_precision": "float32"}  # added after runs were already written

    def __init__(self, cfg: Stage1Config, dataset, stage0_path: str | Path, out_dir: str | Path, *,
                 progress: bool, workers: int | None) -> None:
        super().__init__(cfg, dataset, out_dir, progress=progress)
        check_matmul_precision(cfg.matmul_precision)  # before anything is read or written
        self.stage0_path, self.workers = stage0_path, workers
        self.stage0 = load_stage0(stage0_path)
        self.stage0_sha256 = file_sha256(stage0_path)
        # The frozen encoder and the targets come from stage 0, trained on this dataset's train split;
        # a stage 0 of other data would silently pair its encoder with another dataset's windows.
        if self.stage0.get("dataset_manifest_sha256") != self.manifest_sha256:
            raise CheckpointError(
                f"{stage0_path} was trained on dataset {str(self.stage0.get('dataset_manifest_sha256'))[:12]}..., "
                f"not {self.manifest_sha256[:12]}... (--data {dataset.root}); train stage 0 on this dataset"
            )
        self.objective = ObjectiveConfig(anchor_weight=cfg.anchor_weight, agreement_weight=cfg.agreement_weight)

    @property
    def progress_label(self) -> str:
        return f"stage1 {self.cfg.method} s{self.cfg.seed}"

    def identity(self) -> dict[str, Any]:
        """What must match to resume: the resolved config and the stage-0 checkpoint bytes."""
        return {**config_to_dict(self.cfg), "stage0_sha256": self.stage0_sha256}

    def run_identity(self) -> dict[str, Any]:
        return {"config": config_to_dict(self.cfg), "dataset_manifest_sha256": self.manifest_sha256,
                "stage0_sha256": self.stage0_sha256}

    def check_inputs(self) -> None:
        self.agent_cfg = _stage0_agent_config(self.stage0, self.stage0_path)
        if tuple(self.cfg.horizons) != tuple(self.agent_cfg.horizons):
            raise ConfigError(f"horizons {list(self.cfg.horizons)} differ from the stage-0 agent's "
                              f"{list(self.agent_cfg.horizons)}")

    def build(self) -> tuple[Stage1Model, torch.optim.Optimizer]:
        cfg = self.cfg
        model = Stage1Model(self.agent_cfg, cfg.method, cfg.seed)
        self.target_encoder = LocalEncoder(self.agent_cfg)
        _load_stage0_encoders(model, self.target_encoder, self.stage0, self.stage0_path)
        self.target_encoder.requires_grad_(False)
        self.initial_sha = shared_state_sha256(model)  # before a resume overwrites the weights
        return model, torch.optim.Adam(model.trainable_parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay_at(0))

    def config_record(self) -> dict[str, Any]:
        return {"config": config_to_dict(self.cfg), "dataset_manifest_sha256": self.manifest_sha256,
                "stage0": str(self.stage0_path), "stage0_sha256": self.stage0_sha256,
                "agent_config": self.agent_cfg.to_dict(), "initial_shared_state_sha256": self.initial_sha}

    def build_windows(self) -> tuple[WindowSet, WindowSet]:
        cfg = self.cfg
        compute = _episode_arrays(self.model.agent.encoder, self.target_encoder, cfg.method)
        train = build_window_set(split_episodes(self.dataset.split("train"), cfg.max_train_episodes), compute,
                                 cfg.context, cfg.horizons)
        select = build_window_set(split_episodes(self.dataset.split("model_selection"), cfg.max_selection_episodes),
                                  compute, cfg.context, cfg.horizons)
        return train, select

    @contextlib.contextmanager
    def epoch_loop_context(self) -> Iterator[None]:
        # Training batches run as data-parallel shards, one per torch thread (training.data_parallel).
        with ShardedBatches(self.workers or torch.get_num_threads()) as self.shards:
            yield

    def training_pass_context(self) -> ContextManager[Any]:
        return matmul_precision(self.cfg.matmul_precision)  # training steps only; selection stays float32

    def begin_epoch(self, epoch: int) -> None:
        for group in self.optimizer.param_groups:
            group["weight_decay"] = self.cfg.weight_decay_at(epoch)

    def train_step(self, epoch: int, index: int, n_robots: int, ids: np.ndarray) -> dict[str, float]:
        losses = batch_gradients(self.model, self.train_windows, n_robots, ids, self.objective, self.shards)
        check_finite_loss(losses["total"], epoch, f"train batch {index}")
        nn.utils.clip_grad_norm_(self.model.trainable_parameters(), self.cfg.grad_clip)
        self.optimizer.step()
        return losses

    def selection_pass(self) -> dict[str, float]:
        select = self.select_windows
        return evaluate_split_loss(lambda n, ids: batch_losses(self.model, select, n, ids, self.objective),
                                   select.ordered_batches(self.cfg.batch_size))

    def epoch_record(self, epoch: int, train_means: dict[str, float],
                     selection: dict[str, float]) -> dict[str, Any]:
        """Train losses (window-weighted epoch means), model-selection losses, the schedule's values."""
        cfg, group = self.cfg, self.optimizer.param_groups[0]
        component = "L_CS" if cfg.method == "cs-jepa" else "L_FR"
        return {
            "method": cfg.method,
            "seed": cfg.seed,
            "train_loss": train_means["total"],
            f"train_{component}": train_means["target"],
            "train_L_anchor": train_means["anchor"],
            "selection_loss": selection["total"],
            f"selection_{component}": selection["target"],
            "selection_L_anchor": selection["anchor"],
            "weight_decay": group["weight_decay"],
            "lr": group["lr"],
        }

    def save_best(self, epoch: int, record: dict[str, Any]) -> None:
        atomic_save({"kind": "stage1", "config": config_to_dict(self.cfg),
                     "dataset_manifest_sha256": self.manifest_sha256, "stage0_sha256": self.stage0_sha256, "agent_config": self.agent_cfg.to_dict(),
                     "epoch": epoch, "selection_loss": record["selection_loss"],
                     "state": {"model": self.model.state_dict()}}, self.path("best.pt"))

    def export(self, records: list[dict[str, Any]], selection: SelectionState | None) -> None:
        """Write RUN/deploy.pt: the deployed parameters of the selected epoch."""
        cfg = self.cfg
        best = load_checkpoint(self.path("best.pt"), "stage1")
        model = Stage1Model(self.agent_cfg, cfg.method, cfg.seed)
        model.load_state_dict(best["state"]["model"])
        model.agent.export(self.path("deploy.pt"), {
            "method": cfg.method, "seed": cfg.seed, "epoch": int(best["epoch"]),
            "selection_loss": float(best["selection_loss"]), "dataset_manifest_sha256": self.manifest_sha256,
            "stage0_sha256": self.stage0_sha256,
            "training_config": config_to_dict(cfg)})  # the resolved config, as in every checkpoint


def train_stage1(cfg: Stage1Config, dataset, stage0_path: str | Path, out_dir: str | Path,
                 *, progress: bool = True, workers: int | None = None) -> Stage1Result:
    """Train (or resume, or confirm finished) one stage-1 run into ``out_dir``. Every batch runs as
    ``workers`` data-parallel shards (``training.data_parallel``; default: torch's thread count)."""
    outcome = Stage1Trainer(cfg, dataset, stage0_path, out_dir, progress=progress, workers=workers).run()
    run, selection = outcome.run_dir, outcome.selection
    if outcome.already_finished:
        return Stage1Result(run, selection.best_epoch, selection.best_loss, 0,
                            f"{run}: already finished ({cfg.epochs} epochs, selected epoch "
                            f"{selection.best_epoch}); nothing to do")
    start_epoch = outcome.start_epoch
    summary = (f"{run}: stage1 {cfg.method} seed {cfg.seed}: {outcome.epochs_run} epoch(s) run"
               f"{' (resumed at epoch ' + str(start_epoch) + ')' if start_epoch else ''}, selected epoch "
               f"{selection.best_epoch} (model-selection loss {selection.best_loss:.5f}), precompute "
               f"{outcome.windows_seconds:.1f}s, total {time.perf_counter() - outcome.started:.1f}s -> "
               f"{run / 'deploy.pt'}")
    return Stage1Result(run, selection.best_epoch, selection.best_loss, outcome.epochs_run, summary)


def shared_state_sha256(model: "Stage1Model") -> str:
    """sha256 of the parameters CS-JEPA and Future-Recon share (agent, frozen encoder included,
    and anchor head; not the Future-Recon decoder), in state-dict order: equal for the two methods
    of one seed when they start from bitwise-identical shared state."""
    digest = hashlib.sha256()
    for name, value in model.state_dict().items():
        if not name.startswith("raw_decoder."):
            digest.update(name.encode())
            digest.update(value.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()


__all__ = ["Stage1Model", "Stage1Result", "Stage1Trainer", "train_stage1", "batch_losses", "batch_gradients", "batch_normalisers",
           "load_stage0"]
