"""Atomic checkpoint files, RNG capture/restore, and resume compatibility checks.

A training run writes its resume state after every completed epoch with :func:`atomic_save`
(temporary file in the same folder, fsync, ``os.replace``), so a SIGKILL at any moment leaves
either the previous or the new complete file, never a torn one. The resume state carries the
resolved config and the dataset manifest sha256; :func:`check_resume_compatible` refuses to
continue when either differs.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import random
import sys
import zipfile
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from agents.checkpoint import CheckpointError, describe_kind, torch_error_text  # one error type for every checkpoint
from swarm_common.atomic import atomic_write, atomic_write_text
from swarm_common.one_line import one_line

KILL_ENV = "SWARM_TRAIN_KILL_AT"  # "EPOCH:BATCH" -> the process SIGKILLs itself (resume tests)


def atomic_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` to ``path`` atomically, the folder synced too (the rename survives a power cut)."""
    atomic_write(path, lambda handle: torch.save(obj, handle), sync_folder=True)


# What to pass where a checkpoint of a kind is wanted and the file given is not one.
_PASS_INSTEAD = {
    "stage0": "pass the stage0.pt that `swarm-train stage0` wrote (RUN/stage0.pt)",
    "stage1": "pass the best.pt of a finished stage-1 run (RUN/best.pt)",
    "stage0-epoch": "rerun with a new --out",
    "stage1-epoch": "rerun with a new --out",
}


def load_checkpoint(path: str | os.PathLike, expected_kind: str | tuple[str, ...]) -> dict[str, Any]:
    """Load a training checkpoint dict and check its ``kind``; one-line ``CheckpointError`` else,
    saying what the file is and what to pass instead."""
    path = Path(path)
    kinds = (expected_kind,) if isinstance(expected_kind, str) else tuple(expected_kind)
    instead = "; ".join(dict.fromkeys(_PASS_INSTEAD[k] for k in kinds if k in _PASS_INSTEAD))
    instead = f": {instead}" if instead else ""
    wanted = "/".join(kinds)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; torch's own error is a page long
        raise CheckpointError(f"cannot read checkpoint {path}: truncated, or not a torch checkpoint "
                              f"(no complete zip archive){instead}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise CheckpointError(f"cannot read checkpoint {path}: damaged ({torch_error_text(exc, 100)}){instead}") from None
    if not isinstance(data, dict) or data.get("kind") not in kinds:
        found = describe_kind(data.get("kind")) if isinstance(data, dict) else f"a {type(data).__name__}"
        raise CheckpointError(f"{path} is {found}, not a {wanted} checkpoint{instead}")
    return data


class TrainingDiverged(RuntimeError):
    """A training or model-selection loss is NaN / inf: the epoch is not saved (one-line message)."""


def check_finite_loss(value: float, epoch: int, what: str) -> None:
    """Raise ``TrainingDiverged`` when ``value`` (a loss of ``epoch``) is not finite.

    Stopping before the epoch is saved keeps last.pt, best.pt and the log at the last good epoch
    and the log valid JSON; a diverged run would otherwise train on NaN weights to the end."""
    if not math.isfinite(value):
        raise TrainingDiverged(
            f"training diverged at epoch {epoch} (non-finite loss: {what} is {value}); nothing of epoch "
            f"{epoch} was saved and a rerun diverges again: lower lr (or check the data) and use a new --out"
        )


def load_resume_state(path: str | os.PathLike, kind: str) -> dict[str, Any]:
    """``load_checkpoint`` of a resume file plus a check of the keys resuming reads (one line)."""
    data = load_checkpoint(path, kind)
    epoch = data.get("epoch")
    if (not isinstance(epoch, int) or isinstance(epoch, bool) or epoch < 0 or not isinstance(data.get("state"), dict)
            or not isinstance(data.get("log"), list) or not isinstance(data.get("rng"), dict)):
        raise CheckpointError(f"{path} is a damaged {kind} checkpoint (missing epoch/state/log/rng); use a new --out")
    return data


def restore_training_state(model: torch.nn.Module, optimizer: torch.optim.Optimizer, resume: dict[str, Any],
                           path: str | os.PathLike) -> None:
    """Load model, optimiser and RNG states from a resume file; a damaged one is a CheckpointError."""
    try:
        model.load_state_dict(resume["state"]["model"])
        optimizer.load_state_dict(resume["state"]["optimizer"])
        restore_rng_state(resume["rng"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:  # load_state_dict raises all of these
        raise CheckpointError(f"{path} does not match this run's model ({one_line(exc, limit=160)}); use a new --out") from None


def prepare_run_dir(run: Path) -> None:
    """Create the run folder; an unusable ``--out`` (a file, unwritable) is a one-line CheckpointError.

    Temp files of atomic writes that a killed run left behind (``.NAME.XXXX.tmp``) are removed, so
    a resumed run folder holds the same files as an uninterrupted one."""
    try:
        run.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CheckpointError(f"cannot create run folder {run}: {exc.strerror or type(exc).__name__}") from None
    if not os.access(run, os.W_OK | os.X_OK):
        raise CheckpointError(f"run folder {run} is not writable")
    for stale in run.glob(".*.tmp"):  # atomic_write's names; only a dead writer leaves one
        if stale.is_file():
            stale.unlink(missing_ok=True)


def guard_run_outputs(run: Path, outputs: Sequence[str], resume_file: str, config_file: str,
                      expected: dict[str, Any]) -> None:
    """Refuse (one-line CheckpointError) an ``--out`` whose files this run would overwrite without
    being their run: a folder holding some of ``outputs`` but no ``resume_file`` is another run's (or
    none's), unless its ``config_file`` names this very run (killed before its first epoch ended:
    the same command starts it again). Any of these names taken by a folder is refused too, before
    any work (it failed with a traceback after the last epoch)."""
    for name in (resume_file, *outputs):
        path = run / name
        if path.exists() and not path.is_file():
            raise CheckpointError(f"{path} is not a file, but this run writes it; use another --out")
    if (run / resume_file).exists():
        return  # a run of its own: check_resume_compatible says whether it is this one
    present = [name for name in outputs if (run / name).exists()]
    if not present:
        return
    try:
        saved = json.loads((run / config_file).read_text())
        same = all(saved.get(key) == value for key, value in expected.items())
    except (OSError, ValueError, AttributeError):  # missing, unreadable or not a JSON object
        same = False
    if not same:
        raise CheckpointError(f"{run} already holds {', '.join(present)} of another run and no {resume_file} "
                              f"to resume from; use a new --out (nothing was changed)")


def seed_global_rngs(seed: int) -> None:
    """Seed torch's, numpy's legacy and python's global RNGs from the run seed.

    Training draws only from explicit generators (the globals feed nothing but module constructors,
    whose draws the seeded initialisation overwrites), so the weights do not depend on this. It
    makes the RNG state a resume checkpoint captures a function of the seed, and would make any
    future global draw repeatable instead of silently different on every run."""
    torch.manual_seed(seed)
    np.random.seed(seed & 0xFFFFFFFF)  # the legacy seeder takes 32 bits
    random.seed(seed)


def warn_on_thread_change(resume: dict[str, Any], path: str | os.PathLike) -> None:
    """Warn (a logged warning) when a run resumes at another torch thread count than it last ran with: float32
    reductions are split by thread, so the result is a normal run but not bitwise what an
    uninterrupted run at either count gives. Silent when the count is the same or unrecorded."""
    before, now = resume.get("threads"), torch.get_num_threads()
    if before is not None and before != now:
        # swarm-train's logging prints it as "swarm-train: warning: ..." (hidden by -q)
        logging.getLogger(__name__).warning(
            f"{path} ran at {before} torch thread(s), this resume at {now}: the run is valid but not bitwise "
            f"an uninterrupted run (--threads {before} would be)")


def capture_rng_state() -> dict[str, Any]:
    """Torch, numpy (legacy global) and python RNG states, for bitwise resume."""
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def file_sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes (identifies the stage-0 checkpoint a stage-1 run used)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def check_resume_compatible(
    state: dict[str, Any], config: dict[str, Any], manifest_sha256: str, path: str | os.PathLike
) -> None:
    """Refuse (one line) to continue a run with another dataset or config."""
    if state.get("dataset_manifest_sha256") != manifest_sha256:
        raise CheckpointError(
            f"{path} was trained on dataset {str(state.get('dataset_manifest_sha256'))[:12]}..., "
            f"not {manifest_sha256[:12]}...; use a new --out"
        )
    saved = state.get("config")
    if json.dumps(saved, sort_keys=True) != json.dumps(config, sort_keys=True):
        changed = sorted(
            k for k in set(saved or {}) | set(config) if (saved or {}).get(k) != config.get(k)
        )
        raise CheckpointError(
            f"{path} was trained with a different config (differs in: {', '.join(changed)}); use a new --out"
        )


def kill_point() -> tuple[int, int] | None:
    """Parse ``SWARM_TRAIN_KILL_AT=EPOCH:BATCH`` (test hook for SIGKILL mid-epoch), else None."""
    raw = os.environ.get(KILL_ENV)
    if not raw:
        return None
    epoch, _, batch = raw.partition(":")
    return int(epoch), int(batch or 0)


def maybe_kill(kill_at: tuple[int, int] | None, epoch: int, batch: int) -> None:
    """SIGKILL this process once ``batch`` batches of ``epoch`` are done (no cleanup at all)."""
    if kill_at is not None and kill_at == (epoch, batch):
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


def epoch_bar(total: int, description: str, enabled: bool):
    """tqdm progress bar over an epoch's batches on stderr (shows the running loss)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=description, unit="batch", file=sys.stderr, disable=not enabled,
                dynamic_ncols=True, leave=False)


def train_pass(batches: Sequence[tuple[int, np.ndarray]], train_step: Callable[[int, int, np.ndarray], dict[str, float]],
               *, epoch: int, kill_at: tuple[int, int] | None, description: str, progress: bool) -> dict[str, float]:
    """One epoch's pass over ``batches`` ((n_robots, window ids) each) with a progress bar and the
    SIGKILL test hook; ``train_step(index, n_robots, ids)`` runs one optimiser step and returns its
    loss components. Returns their window-weighted sums."""
    sums: dict[str, float] = {}
    with epoch_bar(len(batches), description, progress) as bar:
        for index, (n_robots, ids) in enumerate(batches):
            maybe_kill(kill_at, epoch, index)
            losses = train_step(index, n_robots, ids)
            for name, value in losses.items():
                sums[name] = sums.get(name, 0.0) + value * len(ids)
            bar.update(1)
            bar.set_postfix(loss=f"{losses['total']:.4f}")
    return sums


def write_log(path: str | os.PathLike, records: list[dict[str, Any]]) -> None:
    """Rewrite a JSONL log from the records of completed epochs (drops a killed epoch's line).

    A non-finite float is written as null: bare NaN / Infinity is not JSON."""
    atomic_write_text(path, "".join(json.dumps(_json_safe(r), sort_keys=True, allow_nan=False) + "\n" for r in records),
                      sync_folder=True)


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


__all__ = [
    "KILL_ENV",
    "epoch_bar",
    "train_pass",
    "write_log",
    "CheckpointError",
    "TrainingDiverged",
    "check_finite_loss",
    "load_resume_state",
    "prepare_run_dir",
    "restore_training_state",
    "atomic_save",
    "load_checkpoint",
    "capture_rng_state",
    "seed_global_rngs",
    "warn_on_thread_change",
    "restore_rng_state",
    "file_sha256",
    "check_resume_compatible",
    "kill_point",
    "maybe_kill",
]
