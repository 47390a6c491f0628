"""The widths a run's messages carry, read from the agent's config: ``WireSpec``.

Robots, the server, the recorder and ``load_record`` size every vector from one ``WireSpec``. It
travels in ``RunConfig.wire`` (the robots' launch config and the run record's config.json), so a
record is read with the sizes it was written with.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from swarm_common.strict_keys import checked_fields


@dataclass(frozen=True)
class WireSpec:
    """Widths on the wire of one run.

    memory_width: floats of a memory h (the memory message's payload).
    obs_width: floats of an observation (the state message; the world's observation channels).
    horizons / tokens / token_width: shape of a prediction Z_hat [horizons, tokens, token_width].
    """

    memory_width: int
    obs_width: int
    horizons: int
    tokens: int
    token_width: int

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"WireSpec.{f.name} must be a positive int, got {value!r}")

    @property
    def z_shape(self) -> tuple[int, int, int]:
        """Shape of one robot's prediction Z_hat: (horizons, tokens, token_width)."""
        return (self.horizons, self.tokens, self.token_width)

    @property
    def z_size(self) -> int:
        """Floats of one prediction message's Z_hat."""
        return self.horizons * self.tokens * self.token_width

    @classmethod
    def from_agent_config(cls, agent_cfg) -> "WireSpec":
        """The widths an agent of config ``agent_cfg`` (``agents.config.AgentConfig``) sends and reads."""
        return cls(memory_width=agent_cfg.memory, obs_width=agent_cfg.obs_dim, horizons=agent_cfg.n_horizons,
                   tokens=agent_cfg.n_tokens, token_width=agent_cfg.token_dim)

    @classmethod
    def default(cls) -> "WireSpec":
        """The widths of the default (untrained) agent: what a run carries."""
        from agents.config import AgentConfig  # imports torch (the agents package): only when needed

        return cls.from_agent_config(AgentConfig())

    def mismatches(self, other: "WireSpec") -> list[str]:
        """``name other != self`` for each width in which ``other`` differs (empty: they agree)."""
        return [f"{f.name.replace('_', ' ')} {getattr(other, f.name)} != {getattr(self, f.name)}"
                for f in fields(self) if getattr(other, f.name) != getattr(self, f.name)]

    def to_dict(self) -> dict:
        """Plain, JSON-ready dict (stored in the run record's config.json)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "WireSpec":
        """Inverse of ``to_dict``; unknown keys are an error (ValueError)."""
        return cls(**checked_fields(cls, values))
