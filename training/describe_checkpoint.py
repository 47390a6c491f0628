"""What a checkpoint file is (``swarm-train describe CKPT``): stage 0, stage 1 or deploy, and for a
stage-0 checkpoint its schedule, why it stopped and its criteria figures.

The kind is read with ``peek_kind`` (nothing the file names is run) before the file is loaded.
A stage-0 checkpoint from before early stopping and the mass figures reads as what it was: a
fixed number of epochs, the last one kept, no mass figures recorded.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from agents.checkpoint import DEPLOY_KIND, PLANNER_KIND, TRAINING_KINDS, describe_kind, load_deploy, peek_kind
from training.checkpointing import CheckpointError, load_checkpoint
from training.config import ConfigError, Stage0Config


def _figure(value: Any, spec: str) -> str:
    return "not recorded" if not isinstance(value, (int, float)) else format(value, spec)


def _logged_record(source: Path, epoch: Any) -> dict[str, Any]:
    """The record of ``epoch`` in the stage0_log.jsonl beside an older checkpoint (which holds
    no criteria of its own); {} if there is none."""
    try:
        records = [json.loads(line) for line in (source.parent / "stage0_log.jsonl").read_text().splitlines()]
    except (OSError, ValueError):
        return {}
    return next((r for r in records if isinstance(r, dict) and r.get("epoch") == epoch), {})


def _schedule(cfg: Stage0Config) -> str:
    if cfg.patience == 0:
        return f"{cfg.epochs} epochs, no early stop, {cfg.keep_epoch} epoch kept"
    return (f"at most {cfg.epochs} epochs, stop after {cfg.patience} without a {cfg.min_delta:g} relative "
            f"improvement of the selection loss, {cfg.keep_epoch} epoch kept")


def stage0_lines(data: dict[str, Any], source: Path) -> list[str]:
    """The stage-0 description lines of a loaded ``stage0.pt``."""
    try:
        cfg = Stage0Config.from_dict({k: v for k, v in data["config"].items() if k != "stage"})
    except (KeyError, TypeError, AttributeError, ConfigError) as exc:
        raise CheckpointError(f"{source}: unreadable stage-0 config ({exc})") from None
    log = data.get("log") if isinstance(data.get("log"), list) else []
    kept = data.get("epoch")
    criteria = data.get("criteria") or {**_logged_record(source, kept), **(data.get("collapse") or {})}
    # No stopping record: a stage0_best.pt of an unfinished run (it has criteria), or a file from
    # before early stopping (a fixed schedule, the last epoch kept).
    stopping = data.get("stopping") or (
        {"reason": "not yet (best epoch so far of an unfinished run)", "epochs_run": (kept or 0) + 1, "best_epoch": None}
        if "criteria" in data else {"reason": "max_epochs (fixed schedule)", "epochs_run": (kept or 0) + 1, "best_epoch": None})
    latent = (data.get("agent_config") or {}).get("latent", "?")
    lines = [
        f"schedule: {_schedule(cfg)}",
        f"stopped: {stopping['reason']} after {stopping['epochs_run']} epoch(s); kept epoch {kept}"
        + (f" (best selection loss at epoch {stopping['best_epoch']})" if stopping.get("best_epoch") is not None else ""),
        f"selection loss {_figure(criteria.get('selection_loss'), '.5f')} (mean-target "
        f"{_figure(criteria.get('selection_mean_target'), '.5f')})",
        f"target encoder on the selection split: effective rank {_figure(criteria.get('target_effective_rank'), '.1f')}"
        f"/{latent}, mean std {_figure(criteria.get('target_std'), '.3f')}",
        f"mass recovery R^2 {_figure(criteria.get('mass_recovery_r2'), '.3f')}; mass column share of Z variance "
        f"{_figure(criteria.get('mass_variance_share'), '.3%')} (standardised "
        f"{_figure(criteria.get('mass_variance_share_standardised'), '.2%')})",
        f"variance floor {cfg.variance_floor:g} (weight {cfg.variance_weight:g}), covariance weight "
        f"{cfg.covariance_weight:g}, seed {cfg.seed}",
    ]
    if log:
        losses = ", ".join(_figure(r.get("selection_loss"), ".4f") for r in log if isinstance(r, dict))
        lines.append(f"selection loss per epoch: {losses}")
    return lines


def describe_checkpoint(path: str | Path) -> str:
    """Lines saying what ``path`` is; a missing, damaged or foreign file is a one-line CheckpointError."""
    source = Path(path)
    if not source.is_file():
        raise CheckpointError(f"checkpoint not found: {source}")
    kind = peek_kind(source)
    if kind == DEPLOY_KIND:
        payload = load_deploy(source)
        meta = payload["meta"]
        count = sum(t.numel() for t in payload["state_dict"].values())
        return "\n".join([f"{source}: {describe_kind(kind)}",
                          f"method {meta.get('method', '?')}, seed {meta.get('seed', '?')}, epoch "
                          f"{meta.get('epoch', '?')}, {count:,} parameters"])
    if kind == PLANNER_KIND:
        payload = load_deploy(source, kind=PLANNER_KIND)
        meta = payload["meta"]
        count = sum(t.numel() for name, t in payload["state_dict"].items() if name != "plans")
        plans = payload["state_dict"].get("plans")
        return "\n".join([f"{source}: {describe_kind(kind)}",
                          f"method {meta.get('method', '?')}, seed {meta.get('seed', '?')}, world {meta.get('world', '?')}, "
                          f"{0 if plans is None else plans.shape[0]} plans, replans every {meta.get('replan_every', '?')} "
                          f"steps, {count:,} parameters",
                          f"made by: {meta.get('command', '?')}"])
    if kind not in TRAINING_KINDS:
        raise CheckpointError(f"{source} is not a checkpoint swarm-train wrote "
                              f"({'kind not readable' if kind is None else describe_kind(kind)})")
    data = load_checkpoint(source, kind)
    lines = [f"{source}: {describe_kind(kind)}"]
    if kind == "stage0":
        lines += stage0_lines(data, source)
    else:
        config = data.get("config") if isinstance(data.get("config"), dict) else {}
        epoch = (f"selected epoch {data.get('epoch', '?')}, selection loss {_figure(data.get('selection_loss'), '.5f')}"
                 if kind == "stage1" else f"last completed epoch {data.get('epoch', '?')}")
        method = "" if kind == "stage0-epoch" else f"method {config.get('method', '?')}, "
        lines.append(f"{method}seed {config.get('seed', '?')}, {epoch}")
    return "\n".join(lines)


__all__ = ["describe_checkpoint", "stage0_lines"]
