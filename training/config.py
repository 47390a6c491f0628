"""Typed training configurations for stage 0 and stage 1, with the paper and smoke presets.

Every field has the paper's default (``Stage1Config``) or our documented reading of it
(``Stage0Config``; the paper does not give a stage-0 schedule, so the paper preset trains up to a
cap of epochs and stops on a plateau of stage 0's own selection loss; ``paper-v1`` is the first,
fixed 3-epoch schedule). ``from_dict`` is strict: an unknown key or a value of
the wrong type is a ``ConfigError`` with a one-line message, which the CLI turns into exit 2.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Union, get_args, get_origin, get_type_hints

from swarm_common.strict_keys import checked_fields

METHODS = ("cs-jepa", "future-recon")
# "paper-v1": the first stage-0 schedule (3 epochs, no early stop, last epoch kept); stage 1 is the
# paper preset under either name.
PRESETS = ("paper", "paper-v1", "smoke")
KEEP_EPOCHS = ("best", "last")  # which stage-0 epoch stage0.pt holds
# How stage-1 training steps run float32 matmuls (training.precision): exactly, or on bfloat16
# inputs with float32 accumulation. The paper's numbers are float32.
MATMUL_PRECISIONS = ("float32", "bfloat16")


# Seeds feed numpy SeedSequence (>= 0 only) and torch.Generator.manual_seed(seed + stream offset
# of a few million, < 2**64), so 0 .. 2**63 - 1 is safe for every consumer.
MAX_SEED = 2**63 - 1
_INT64 = 2**63


class ConfigError(ValueError):
    """A configuration value or key is invalid (message is one line, fit for a CLI)."""


@dataclass(frozen=True)
class _Base:
    """Shared strict (de)serialisation for the config dataclasses."""

    stage: ClassVar[str] = ""

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-compatible dict (tuples become lists)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "_Base":
        """Build from a dict; unknown keys or wrongly typed values raise ``ConfigError``."""
        data = checked_fields(cls, data, what=f"{cls.stage} config", error=ConfigError)
        hints = get_type_hints(cls)
        values = {name: _coerce(cls.stage, name, hints[name], value) for name, value in data.items()}
        cfg = cls(**values)
        cfg.validate()
        return cfg

    def replace(self, **changes: Any) -> "_Base":
        """Copy with changed fields, validated like ``from_dict``."""
        merged = self.to_dict()
        merged.update(changes)
        return type(self).from_dict(merged)

    def with_overrides(self, assignments: list[str]) -> "_Base":
        """Apply CLI ``key=value`` strings (values parsed by the field's type)."""
        hints = get_type_hints(type(self))
        changes: dict[str, Any] = {}
        for item in assignments:
            key, sep, raw = item.partition("=")
            key = key.strip()
            if not sep or not key:
                raise ConfigError(f"--set expects key=value, got {item!r}")
            if key not in hints or key.startswith("_"):
                known = ", ".join(sorted(f.name for f in fields(self)))
                raise ConfigError(f"unknown {self.stage} config key: {key} (known: {known})")
            changes[key] = _parse_text(self.stage, key, hints[key], raw.strip())
        return self.replace(**changes)

    def validate(self) -> None:
        """Check value ranges shared by both stages."""
        for f in fields(self):
            value = getattr(self, f.name)
            # `x <= 0` is False for NaN, so range checks below would let NaN / inf through.
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"{self.stage}.{f.name} must be a finite number, got {value}")
            # torch / numpy take seeds and sizes as 64-bit integers; bigger ones overflow later.
            items = value if isinstance(value, tuple) else (value,)
            if any(isinstance(v, int) and not -_INT64 <= v < _INT64 for v in items):
                raise ConfigError(f"{self.stage}.{f.name} is out of range, got {value!r}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"seed must be an integer in 0..{MAX_SEED}, got {self.seed}")
        if self.epochs < 1:
            raise ConfigError(f"epochs must be >= 1, got {self.epochs}")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.lr <= 0:
            raise ConfigError(f"lr must be > 0, got {self.lr}")
        if self.grad_clip <= 0:
            raise ConfigError(f"grad_clip must be > 0, got {self.grad_clip}")
        if self.context < 2:
            raise ConfigError(f"context must be >= 2 frames, got {self.context}")
        if not self.horizons or any(h < 1 for h in self.horizons) or list(self.horizons) != sorted(
            set(self.horizons)
        ):
            raise ConfigError(f"horizons must be increasing positive integers, got {self.horizons}")
        if self.max_train_episodes < 0 or self.max_selection_episodes < 0:
            raise ConfigError("max_*_episodes must be >= 0 (0 = all)")


@dataclass(frozen=True)
class Stage0Config(_Base):
    """Stage 0: mean-target JEPA pretraining of the local encoder (unlabelled train split).

    The online encoder + GRU backbone predicts, for t+h, the active-set mean of the EMA target
    encoder's embeddings. Collapse guards: stop-gradient EMA target (I-JEPA), a VICReg-style
    variance hinge on the online embeddings (``variance_weight``) and a logged collapse metric.
    """

    stage: ClassVar[str] = "stage0"
    # Fields added after configs were written -> the value those configs meant: a saved config
    # without them loads as what it was (a fixed number of epochs, the last one kept).
    later_fields: ClassVar[dict[str, Any]] = {"patience": 0, "min_delta": 0.005, "keep_epoch": "last"}
    seed: int = 0
    epochs: int = 40  # the cap; the paper does not fix a stage-0 schedule (docs/training.md)
    patience: int = 4  # stop after this many epochs without a min_delta relative improvement of the
    # selection loss (0 = no early stop: run all ``epochs``)
    min_delta: float = 0.005  # relative improvement of the reference selection loss that resets patience
    keep_epoch: str = "best"  # stage0.pt holds the lowest-selection-loss epoch ("best") or the last
    batch_size: int = 256  # windows per batch
    lr: float = 5e-4
    weight_decay: float = 1e-6  # Adam L2 (coupled), constant in stage 0
    grad_clip: float = 1.0
    ema_start: float = 0.99  # target momentum, cosine-annealed to ema_end over all steps; faster
    ema_end: float = 0.999  # than I-JEPA's 0.996 -> 1 because stage 0 runs ~1k steps, not 100k
    variance_weight: float = 1.0  # VICReg-style std hinge (guards against complete collapse)
    variance_floor: float = 1.0  # hinge target for the per-dimension embedding std (0: hinge off)
    covariance_weight: float = 0.04  # VICReg off-diagonal covariance (guards against dimensional
    # collapse: without it the hinge is met by scaling up one or two directions); 25:1 as VICReg
    context: int = 16  # frames per window
    horizons: tuple[int, ...] = (2, 4)
    max_train_episodes: int = 0  # 0 = all episodes of the train split
    max_selection_episodes: int = 0

    def validate(self) -> None:
        super().validate()
        if self.weight_decay < 0:
            raise ConfigError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if not 0.0 <= self.ema_start <= self.ema_end <= 1.0:
            raise ConfigError("need 0 <= ema_start <= ema_end <= 1")
        if self.variance_weight < 0 or self.variance_floor < 0 or self.covariance_weight < 0:
            raise ConfigError("variance_weight, variance_floor and covariance_weight must be >= 0")
        if self.patience < 0:
            raise ConfigError(f"patience must be >= 0 (0 = no early stop), got {self.patience}")
        if not 0.0 <= self.min_delta < 1.0:
            raise ConfigError(f"min_delta must be in [0, 1), got {self.min_delta}")
        if self.keep_epoch not in KEEP_EPOCHS:
            raise ConfigError(f"keep_epoch must be one of {', '.join(KEEP_EPOCHS)}, got {self.keep_epoch!r}")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Stage0Config":
        """Like ``_Base.from_dict``; a key of ``later_fields`` that ``data`` lacks takes its old value."""
        if isinstance(data, dict):
            data = {**cls.later_fields, **data}
        return super().from_dict(data)


@dataclass(frozen=True)
class Stage1Config(_Base):
    """Stage 1: CS-JEPA or Future-Recon on top of the frozen stage-0 encoders (paper schedule)."""

    stage: ClassVar[str] = "stage1"
    method: str = "cs-jepa"
    seed: int = 0
    epochs: int = 50
    batch_size: int = 256  # windows per batch
    lr: float = 5e-4
    weight_decay_start: float = 1e-7  # cosine over epochs, Adam L2 (coupled) weight decay
    weight_decay_end: float = 1e-6
    grad_clip: float = 1.0
    anchor_weight: float = 2.0  # lambda for L_anchor, same for both methods
    agreement_weight: float = 0.0  # the paper fixes it to zero; any other value is rejected
    context: int = 16
    horizons: tuple[int, ...] = (2, 4)
    max_train_episodes: int = 0  # 0 = all episodes of the split
    max_selection_episodes: int = 0
    matmul_precision: str = "float32"  # "bfloat16": faster training steps on CPUs with AMX (docs/training.md)

    def validate(self) -> None:
        super().validate()
        if self.matmul_precision not in MATMUL_PRECISIONS:
            raise ConfigError(f"matmul_precision must be one of {', '.join(MATMUL_PRECISIONS)}, "
                              f"got {self.matmul_precision!r}")
        if self.method not in METHODS:
            raise ConfigError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.weight_decay_start < 0 or self.weight_decay_end < 0:
            raise ConfigError("weight decay must be >= 0")
        if self.anchor_weight < 0:
            raise ConfigError(f"anchor_weight must be >= 0, got {self.anchor_weight}")
        if self.agreement_weight != 0.0:
            raise ConfigError("agreement_weight is fixed to 0 (no consensus loss, see the paper)")

    def weight_decay_at(self, epoch: int) -> float:
        """Cosine schedule over epochs: ``weight_decay_start`` at epoch 0 -> ``_end`` at the last."""
        if self.epochs == 1:
            return self.weight_decay_start
        progress = epoch / (self.epochs - 1)  # 0 .. 1
        cos = 0.5 * (1.0 + math.cos(math.pi * progress))  # 1 -> 0
        return self.weight_decay_end + (self.weight_decay_start - self.weight_decay_end) * cos


StageConfig = Union[Stage0Config, Stage1Config]

# Smoke: the smoke dataset (12 train episodes of 40 frames) in a few seconds per run.
_SMOKE_COMMON = dict(batch_size=64)


def preset(name: str, stage: str) -> StageConfig:
    """The ``paper``, ``paper-v1`` or ``smoke`` preset for ``stage`` ("stage0" or "stage1")."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
    if stage == "stage0":
        if name == "paper":
            return Stage0Config()
        if name == "paper-v1":
            return Stage0Config(epochs=3, patience=0, keep_epoch="last")
        return Stage0Config(epochs=2, **_SMOKE_COMMON)
    if stage == "stage1":
        if name in ("paper", "paper-v1"):
            return Stage1Config()
        return Stage1Config(epochs=3, lr=2e-3, **_SMOKE_COMMON)
    raise ConfigError(f"unknown stage {stage!r}")


def config_from_dict(data: dict[str, Any]) -> StageConfig:
    """Rebuild a config saved by ``config_to_dict`` (dispatching on its ``stage`` key)."""
    data = dict(data)
    stage = data.pop("stage", None)
    if stage == "stage0":
        return Stage0Config.from_dict(data)
    if stage == "stage1":
        return Stage1Config.from_dict(data)
    raise ConfigError(f"config has unknown stage {stage!r}")


def config_to_dict(cfg: StageConfig) -> dict[str, Any]:
    """Dict with a ``stage`` tag, for checkpoints and RUN/config.json."""
    return {"stage": cfg.stage, **cfg.to_dict()}


def config_json(cfg: StageConfig) -> str:
    """Canonical JSON (sorted keys) used to compare configs on resume."""
    return json.dumps(config_to_dict(cfg), sort_keys=True)


def _coerce(stage: str, name: str, hint: Any, value: Any) -> Any:
    """Type-check a value from a dict (JSON lists become tuples; ints are accepted as floats)."""
    if get_origin(hint) is tuple:
        (item_type, _) = get_args(hint)
        if not isinstance(value, (list, tuple)) or not all(
            isinstance(v, item_type) and not isinstance(v, bool) for v in value
        ):
            raise ConfigError(f"{stage}.{name} must be a list of {item_type.__name__}, got {value!r}")
        return tuple(value)
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, hint) or (hint is not bool and isinstance(value, bool)):
        raise ConfigError(f"{stage}.{name} must be {hint.__name__}, got {value!r}")
    return value


def set_text(value: Any) -> str:
    """A config value as ``--set KEY=TEXT`` parses it back exactly (the inverse of ``_parse_text``:
    lists comma-separated, floats by ``repr``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return ",".join(map(set_text, value))
    return repr(value) if isinstance(value, float) else str(value)


# Fields that name a stage-1 run rather than how it was trained.
_RUN_IDENTITY = ("seed", "method")


def stage1_deviations(recorded: dict[str, Any]) -> list[str]:
    """``"field = value (paper: default)"`` for every field of a recorded stage-1 config
    (``RUN/config.json``'s ``config``) that departs from the paper preset. Seed and method name the
    run, so they are not deviations; a field the record predates had its default value then."""
    paper = Stage1Config().to_dict()
    return [f"{key} = {set_text(recorded[key])} (paper: {set_text(default)})"
            for key, default in paper.items()
            if key not in _RUN_IDENTITY and key in recorded and recorded[key] != default]


def _parse_text(stage: str, name: str, hint: Any, raw: str) -> Any:
    """Parse a CLI string by the field's type (tuples as comma-separated lists)."""
    try:
        if get_origin(hint) is tuple:
            (item_type, _) = get_args(hint)
            return tuple(item_type(part) for part in raw.split(",") if part.strip())
        if hint is bool:
            if raw.lower() in ("1", "true", "yes"):
                return True
            if raw.lower() in ("0", "false", "no"):
                return False
            raise ValueError(raw)
        if hint is int:
            return int(raw)
        if hint is float:
            return float(raw)
        return raw
    except ValueError:
        raise ConfigError(f"{stage}.{name}: cannot parse {raw!r} as {getattr(hint, '__name__', hint)}") from None


__all__ = [
    "KEEP_EPOCHS",
    "MATMUL_PRECISIONS",
    "MAX_SEED",
    "METHODS",
    "PRESETS",
    "ConfigError",
    "Stage0Config",
    "Stage1Config",
    "StageConfig",
    "preset",
    "config_from_dict",
    "config_to_dict",
    "config_json",
    "set_text",
    "stage1_deviations",
]
