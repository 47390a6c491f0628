"""Typed configuration of the receiver-local agent (paper defaults)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from swarm_common.strict_keys import checked_fields

# Observation layout (docs/contracts.md): channels 0..5 are position, velocity and task vector,
# channel 6 is the active bit, channel 7 the (always zero) episode clock, 8..9 the action channels.
ACTIVE_CHANNEL = 6
# The encoder reads only channels [0, ENCODER_CHANNELS): the clock and action channels have no
# weights at all, so they cannot leak into the representation even if they were non-zero.
ENCODER_CHANNELS = 7


@dataclass(frozen=True)
class AgentConfig:
    """Widths of the deployed agent: local encoder, GRU memory and role-conditioned predictor.

    obs_dim: observation width (10, see docs/contracts.md).
    hidden: hidden width of every MLP (encoder, predictor).
    latent: width of the local embedding e.
    memory: width of the recurrent memory h (the 256-byte message).
    n_tokens: number of target tokens (1 global + 4x4 spatial anchors).
    token_dim: width of one token (64-D embedding + 1 mass coordinate).
    horizons: predicted future offsets, forecast recursively in this order.
    """

    obs_dim: int = 10
    hidden: int = 128
    latent: int = 64
    memory: int = 64
    n_tokens: int = 17
    token_dim: int = 65
    horizons: tuple[int, ...] = (2, 4)

    def __post_init__(self) -> None:
        for name in ("obs_dim", "hidden", "latent", "memory", "n_tokens", "token_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"AgentConfig.{name} must be a positive int, got {value!r}")
        if self.obs_dim < ENCODER_CHANNELS:
            raise ValueError(f"AgentConfig.obs_dim must be >= {ENCODER_CHANNELS}, got {self.obs_dim}")
        horizons = tuple(self.horizons)
        if not horizons or any(not isinstance(h, int) or h <= 0 for h in horizons) or list(horizons) != sorted(set(horizons)):
            raise ValueError(f"AgentConfig.horizons must be strictly increasing positive ints, got {self.horizons!r}")
        object.__setattr__(self, "horizons", horizons)

    @property
    def n_horizons(self) -> int:
        """Number of predicted horizons."""
        return len(self.horizons)

    @property
    def target_dim(self) -> int:
        """Width of one flattened collective prediction Z (17 * 65 = 1105)."""
        return self.n_tokens * self.token_dim

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON / weights_only-safe); horizons become a list."""
        out = dataclasses.asdict(self)
        out["horizons"] = list(self.horizons)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "AgentConfig":
        """Build from a dict; unknown keys are an error."""
        kwargs = checked_fields(cls, data)
        if "horizons" in kwargs:
            kwargs["horizons"] = tuple(kwargs["horizons"])
        return cls(**kwargs)
