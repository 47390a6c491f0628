"""Deployment checkpoint: atomic write, strict validated read (torch.load weights_only=True)."""
from __future__ import annotations

import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import IO, Any, Callable

import torch

DEPLOY_KIND = "deploy"
DEPLOY_FORMAT_VERSION = 1
_DEPLOY_KEYS = {"kind", "format_version", "agent_config", "state_dict", "meta"}


class CheckpointError(Exception):
    """A deployment checkpoint is missing, unreadable, corrupt or does not match the agent."""


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def save_deploy(path: str | os.PathLike, agent_config: dict, state_dict: dict[str, torch.Tensor], meta: dict) -> None:
    """Write ``{"kind": "deploy", "format_version": 1, agent_config, state_dict, meta}`` atomically.

    The payload goes to a temporary file in the destination folder and is renamed over ``path``,
    so a reader never sees a half-written checkpoint.
    """
    if not isinstance(meta, dict):
        raise TypeError(f"meta must be a dict, got {type(meta).__name__}")
    try:  # weights_only loading accepts plain containers and scalars only
        json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"meta must hold plain JSON values (str, int, float, bool, None, list, dict): {exc}") from None
    payload = {
        "kind": DEPLOY_KIND,
        "format_version": DEPLOY_FORMAT_VERSION,
        "agent_config": dict(agent_config),
        "state_dict": {name: tensor.detach().cpu().clone() for name, tensor in state_dict.items()},
        "meta": dict(meta),
    }
    atomic_write(path, lambda handle: torch.save(payload, handle))


def atomic_write(path: str | os.PathLike, write: Callable[[IO[Any]], None], *, binary: bool = True) -> None:
    """Write a file atomically: ``write(handle)`` into a same-folder temp file, fsync, rename.

    A crash at any point leaves either the old file or the new one, never a torn file."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8"})) as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, target)
    except BaseException:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)
        raise


def load_deploy(path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate a deployment checkpoint; any problem -> CheckpointError (one line)."""
    source = Path(path)
    if not source.is_file():
        raise CheckpointError(f"deployment checkpoint not found: {source}")
    if not zipfile.is_zipfile(source):  # torch.save writes a zip archive; torch's own error is a page long
        raise CheckpointError(f"{source} is not a torch checkpoint (not a zip archive: truncated or another file)")
    try:
        payload = torch.load(source, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated / foreign files
        raise CheckpointError(f"cannot read deployment checkpoint {source}: {_one_line(exc)[:200]}") from None
    if not isinstance(payload, dict):
        raise CheckpointError(f"{source} is not a deployment checkpoint (top level is {type(payload).__name__})")
    if payload.get("kind") != DEPLOY_KIND:
        raise CheckpointError(f"{source} has kind {payload.get('kind')!r}, expected {DEPLOY_KIND!r}")
    if payload.get("format_version") != DEPLOY_FORMAT_VERSION:
        raise CheckpointError(
            f"{source} has format_version {payload.get('format_version')!r}, expected {DEPLOY_FORMAT_VERSION}"
        )
    if set(payload) != _DEPLOY_KEYS:
        extra = sorted(set(payload) - _DEPLOY_KEYS)
        missing = sorted(_DEPLOY_KEYS - set(payload))
        raise CheckpointError(f"{source} has wrong top-level keys (missing {missing}, unexpected {extra})")
    state = payload["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{source} state_dict is not a dict of tensors")
    bad = [name for name, tensor in state.items() if not torch.isfinite(tensor).all()]
    if bad:
        raise CheckpointError(f"{source} has non-finite values in {bad[:3]}")
    if not isinstance(payload["agent_config"], dict) or not isinstance(payload["meta"], dict):
        raise CheckpointError(f"{source} agent_config/meta must be dicts")
    return payload


def load_state_strict(module: torch.nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Strictly load ``state`` into ``module``; missing/unexpected keys or shapes -> CheckpointError."""
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"{source} does not match the agent: missing keys {missing[:4]}, unexpected keys {unexpected[:4]}")
    wrong = [n for n, t in state.items() if tuple(t.shape) != tuple(expected[n].shape)]
    if wrong:
        name = wrong[0]
        raise CheckpointError(
            f"{source} shape mismatch for {name}: {tuple(state[name].shape)} vs {tuple(expected[name].shape)}"
        )
    module.load_state_dict(state, strict=True)
