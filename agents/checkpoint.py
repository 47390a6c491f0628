"""Deployment checkpoint: atomic write, strict validated read (torch.load weights_only=True)."""
from __future__ import annotations

import json
import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from agents.config import AgentConfig
from swarm_common.atomic import atomic_write
from swarm_common.one_line import one_line

DEPLOY_KIND = "deploy"
PLANNER_KIND = "planner"  # agent + plan encoder + plan head (agents.planner)
DEPLOY_FORMAT_VERSION = 1
_DEPLOY_KEYS = {"kind", "format_version", "agent_config", "state_dict", "meta"}
# Bounds on what a checkpoint's agent_config may declare: far above the paper's widths (10..128)
# and horizons (2, 4), far below what would exhaust memory while the model is being built.
MAX_WIDTH = 4096
MAX_HORIZONS = 64
MAX_HORIZON_STEP = 4096
# The deployed agent is float32 throughout; anything else would be cast silently on load
# (complex -> real drops the imaginary part, float16 loses precision).
DEPLOY_DTYPE = torch.float32


# The checkpoints the training stages write, by kind: what each one is (for the error that names
# a file given where another kind belongs).
TRAINING_KINDS = {
    "stage0": "a stage-0 checkpoint",
    "stage0-epoch": "a stage-0 resume checkpoint",
    "stage1": "a stage-1 best-epoch checkpoint",
    "stage1-epoch": "a stage-1 resume checkpoint",
}
_ANSI_ESCAPE = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_TORCH_SOURCE_TAG = re.compile(r"\[enforce fail at [^\]]*\]\s*\.?\s*")  # where in torch's C++ it failed
_PEEK_LIMIT = 16 * 1024 * 1024  # bytes of a checkpoint's pickle read to find its kind


class CheckpointError(Exception):
    """A deployment checkpoint is missing, unreadable, corrupt or does not match the agent."""


def describe_kind(kind: object) -> str:
    """What a checkpoint of ``kind`` is, for an error line ("a stage-1 resume checkpoint (kind 'stage1-epoch')")."""
    known = {DEPLOY_KIND: "a deploy checkpoint", PLANNER_KIND: "a planner checkpoint (agent + plan head)",
             **TRAINING_KINDS}
    return f"{known[kind]} (kind {kind!r})" if kind in known else f"a checkpoint of kind {kind!r}"


def torch_error_text(exc: BaseException, limit: int = 160) -> str:
    """A torch loading error as one plain line: its type and first sentence, without terminal
    escape codes, cut at a word (torch's own texts run to a page of advice)."""
    text = one_line(_TORCH_SOURCE_TAG.sub("", _ANSI_ESCAPE.sub("", str(exc))))
    text = re.split(r"(?<=\.)\s+(?=[A-Z(])", text, maxsplit=1)[0].rstrip(". ") if text else ""
    if len(text) > limit:
        text = text[:limit].rsplit(" ", 1)[0] + " ..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class _Anything(dict):
    """What every class a peeked pickle names becomes: nothing of the file's choosing runs."""

    def __init__(self, *args, **kwargs):
        super().__init__()

    def __call__(self, *args, **kwargs):
        return _Anything()

    def __setstate__(self, state):
        pass

    def append(self, item):
        pass

    def extend(self, items):
        pass


class _KindPeek(pickle.Unpickler):
    def find_class(self, module, name):
        return _Anything

    def persistent_load(self, pid):
        return None


def peek_kind(path: str | os.PathLike) -> object:
    """The top-level ``kind`` of a torch checkpoint that ``weights_only`` loading refuses, read
    without running anything the file names (every class is a stand-in, tensors are skipped);
    None if it cannot be told."""
    try:
        with zipfile.ZipFile(path) as archive:
            names = [n for n in archive.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
            if len(names) != 1 or archive.getinfo(names[0]).file_size > _PEEK_LIMIT:
                return None
            data = _KindPeek(archive.open(names[0])).load()
    except Exception:  # any damage: the kind cannot be told
        return None
    return data.get("kind") if type(data) is dict else None


def _not_a_deploy_checkpoint(source: Path, kind: object, wanted: str = DEPLOY_KIND) -> CheckpointError:
    """The error for a training checkpoint given where a deploy checkpoint belongs."""
    if wanted == PLANNER_KIND:
        return CheckpointError(f"{source} is {describe_kind(kind)}, not a planner checkpoint: make one with "
                               f"swarm-train planner (it writes OUT/planner.pt)")
    if kind == PLANNER_KIND:
        instead = "give it to swarm-run --agent, or pass the deploy.pt of a stage-1 run"
    elif str(kind).startswith("stage1"):
        instead = f"pass {source.parent / 'deploy.pt'}"
    else:
        instead = "pass the deploy.pt of a stage-1 run (swarm-train stage1 writes RUN/deploy.pt)"
    return CheckpointError(f"{source} is {describe_kind(kind)}, not a deploy checkpoint: {instead}")


def save_deploy(path: str | os.PathLike, agent_config: dict, state_dict: dict[str, torch.Tensor], meta: dict,
                kind: str = DEPLOY_KIND) -> None:
    """Write ``{"kind": kind, "format_version": 1, agent_config, state_dict, meta}`` atomically.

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
        "kind": kind,
        "format_version": DEPLOY_FORMAT_VERSION,
        "agent_config": dict(agent_config),
        "state_dict": {name: tensor.detach().cpu().clone() for name, tensor in state_dict.items()},
        "meta": dict(meta),
    }
    atomic_write(path, lambda handle: torch.save(payload, handle))


def load_deploy(path: str | os.PathLike, kind: str = DEPLOY_KIND) -> dict[str, Any]:
    """Read and validate a deployment checkpoint of ``kind``; any problem -> CheckpointError (one line).

    Checked: the top-level layout, an ``agent_config`` within the bounds of
    ``agent_config_from_dict``, and a state_dict of dense, finite float32 CPU tensors. Names and
    shapes against the agent are ``Agent.load``'s part."""
    source = Path(path)
    if not source.is_file():
        raise CheckpointError(f"deployment checkpoint not found: {source}")
    if not zipfile.is_zipfile(source):  # torch.save writes a zip archive; torch's own error is a page long
        raise CheckpointError(f"{source} is not a torch checkpoint (not a zip archive: truncated or another file)")
    try:
        payload = torch.load(source, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated / foreign files
        found = peek_kind(source)  # a training resume file holds more than weights_only allows
        if found in TRAINING_KINDS:
            raise _not_a_deploy_checkpoint(source, found, kind) from None
        raise CheckpointError(f"cannot read deployment checkpoint {source}: {torch_error_text(exc)}") from None
    if not isinstance(payload, dict):
        raise CheckpointError(f"{source} is not a deployment checkpoint (top level is {type(payload).__name__})")
    if payload.get("kind") in TRAINING_KINDS or payload.get("kind") in (DEPLOY_KIND, PLANNER_KIND) and payload.get("kind") != kind:
        raise _not_a_deploy_checkpoint(source, payload["kind"], kind)
    if payload.get("kind") != kind:
        raise CheckpointError(f"{source} has kind {payload.get('kind')!r}, expected {kind!r}")
    if payload.get("format_version") != DEPLOY_FORMAT_VERSION:
        raise CheckpointError(
            f"{source} has format_version {payload.get('format_version')!r}, expected {DEPLOY_FORMAT_VERSION}"
        )
    if set(payload) != _DEPLOY_KEYS:
        extra = sorted(set(payload) - _DEPLOY_KEYS)
        missing = sorted(_DEPLOY_KEYS - set(payload))
        raise CheckpointError(f"{source} has wrong top-level keys (missing {missing}, unexpected {extra})")
    if not isinstance(payload["agent_config"], dict) or not isinstance(payload["meta"], dict):
        raise CheckpointError(f"{source} agent_config/meta must be dicts")
    agent_config_from_dict(payload["agent_config"], str(source))
    state = payload["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise CheckpointError(f"{source} state_dict is not a dict of named tensors")
    for name, tensor in state.items():
        _check_tensor(name, tensor, str(source))
    bad = [name for name, tensor in state.items() if not torch.isfinite(tensor).all()]
    if bad:
        raise CheckpointError(f"{source} has non-finite values in {bad[:3]}")
    return payload


def _check_tensor(name: str, tensor: torch.Tensor, source: str) -> None:
    """A deployed weight must be a plain dense float32 tensor (checked before any op runs on it:
    sparse / quantized tensors fail deep inside torch with a page-long error)."""
    if type(tensor) is not torch.Tensor and not isinstance(tensor, torch.nn.Parameter):
        raise CheckpointError(f"{source} tensor {name} is a {type(tensor).__name__}, not a plain tensor")
    if tensor.layout != torch.strided:
        raise CheckpointError(f"{source} tensor {name} has layout {tensor.layout}, expected a dense (strided) tensor")
    if tensor.dtype != DEPLOY_DTYPE:
        raise CheckpointError(f"{source} tensor {name} has dtype {tensor.dtype}, expected {DEPLOY_DTYPE}")
    if tensor.device.type != "cpu":
        raise CheckpointError(f"{source} tensor {name} is on device {tensor.device}, expected cpu")


def agent_config_from_dict(data: Any, source: str) -> AgentConfig:
    """The ``AgentConfig`` a checkpoint records, within ``MAX_WIDTH`` / ``MAX_HORIZONS`` /
    ``MAX_HORIZON_STEP``; anything else is a one-line ``CheckpointError`` (nothing is built)."""
    try:
        cfg = AgentConfig.from_dict(data)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{source} has an invalid agent_config: {one_line(str(exc), limit=200)}") from None
    for name in ("obs_dim", "hidden", "latent", "memory", "n_tokens", "token_dim"):
        value = getattr(cfg, name)
        if value > MAX_WIDTH:
            raise CheckpointError(f"{source} has an invalid agent_config: {name} = {value} is above {MAX_WIDTH}")
    if len(cfg.horizons) > MAX_HORIZONS or cfg.horizons[-1] > MAX_HORIZON_STEP:
        raise CheckpointError(f"{source} has an invalid agent_config: horizons {list(cfg.horizons)[:8]} exceed "
                              f"{MAX_HORIZONS} horizons or step {MAX_HORIZON_STEP}")
    return cfg


def check_state_shapes(expected: dict[str, tuple[int, ...]], state: dict[str, torch.Tensor], source: str) -> None:
    """Names and shapes of ``state`` must be exactly ``expected``; otherwise a one-line ``CheckpointError``."""
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"{source} does not match the agent: missing keys {missing[:4]}, unexpected keys {unexpected[:4]}")
    wrong = [n for n, t in state.items() if tuple(t.shape) != tuple(expected[n])]
    if wrong:
        name = wrong[0]
        raise CheckpointError(
            f"{source} shape mismatch for {name}: {tuple(state[name].shape)} vs {tuple(expected[name])}"
        )


def load_state_strict(module: torch.nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Strictly load ``state`` into ``module``: names, shapes, dtypes and layout must match the
    module's own tensors exactly (``load_state_dict`` would cast a dtype silently); else ``CheckpointError``."""
    expected = module.state_dict()
    check_state_shapes({n: tuple(t.shape) for n, t in expected.items()}, state, source)
    for name, tensor in state.items():
        if tensor.layout != torch.strided or tensor.dtype != expected[name].dtype:
            raise CheckpointError(f"{source} tensor {name} is {tensor.layout} {tensor.dtype}, expected a dense "
                                  f"{expected[name].dtype} tensor")
    module.load_state_dict(state, strict=True)
