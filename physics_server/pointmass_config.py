"""Configuration of the batched point-mass world: ``PointMassConfig`` and the start layouts.

``LAYOUTS`` names the initial layouts an episode draws from, ``LAYOUT_GAIN_SCALES`` the gain
multipliers paired with each; both are used by ``physics_server.pointmass_draws``. See docs/world.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from physics_server.units import DT, EPISODE_STEPS, V_REF
from swarm_common.strict_keys import checked_fields

LAYOUTS: tuple[str, ...] = ("flock", "mill", "split", "scatter")
LAYOUT_GAIN_SCALES: dict[str, tuple[float, float, float, float, float]] = {
    # multipliers of the drawn (alignment, cohesion, separation, cruise, task) gains
    "flock": (1.0, 1.0, 1.0, 1.0, 1.0),
    "mill": (0.0, 1.5, 1.0, 1.5, 0.0),      # self-propulsion + attraction, no alignment -> mills
    "split": (1.0, 0.3, 1.0, 1.0, 0.5),     # weak cohesion lets the two halves separate
    "scatter": (1.0, 0.5, 1.0, 1.0, 1.0),   # spread-out start, weaker cohesion
}
"""Why: each layout is paired with gains that let its regime (flocking, milling, fragmenting,
losing connectivity) develop; nominal-gain episodes keep the nominal law gains unscaled."""


@dataclass(frozen=True)
class PointMassConfig:
    """Configuration of the point-mass world (paper defaults). Ranges are (low, high) uniform."""

    steps: int = EPISODE_STEPS
    dt: float = DT
    process_noise: float = 0.02          # std of the velocity noise added per step
    alignment_range: tuple[float, float] = (0.2, 1.6)
    cohesion_range: tuple[float, float] = (0.02, 0.5)
    separation_range: tuple[float, float] = (1.0, 2.6)
    cruise_range: tuple[float, float] = (0.2, 0.9)
    nominal_gain_prob: float = 0.2       # episodes that use exactly (0.9, 0.12, 1.8, 0.55)
    layout_weights: tuple[float, float, float, float] = (0.3, 0.3, 0.2, 0.2)  # LAYOUTS order
    initial_speed_range: tuple[float, float] = (0.5, 1.2)
    layout_spacing: float = 0.07         # arena units between robots in a compact layout
    dropout_episode_prob: float = 0.4    # episodes in which robots drop out
    dropout_max_fraction: float = 0.3    # at most this fraction of robots drops out
    rejoin_prob: float = 0.3             # a dropped robot comes back later with this probability
    kick_episode_prob: float = 0.5       # episodes with velocity kicks
    kick_max_count: int = 2              # kicks per kicked episode: 1..kick_max_count
    kick_fraction_range: tuple[float, float] = (0.2, 0.6)  # fraction of robots kicked together
    kick_speed_range: tuple[float, float] = (0.8, 2.0)     # kick magnitude, normalised speed
    n_avoid: int = 4                     # nearest sensed robots used for separation
    v_ref: float = V_REF                 # arena units per second of one normalised velocity unit
    # Within-episode regime switches: at each switch the episode draws a new regime (a layout's
    # gain scales, with fresh law and task gains, as at the start) and, with task_switch_prob, a
    # new task goal (flocking: a new heading; formation / coverage: the targets shifted together).
    regime_switches: tuple[int, int] = (0, 0)  # inclusive range per episode (as many as fit)
    regime_min_gap: int = 20             # frames from the start, the end and between switches
    task_switch_prob: float = 0.0
    target_shift_max: float = 0.3        # largest shift of a target set per axis, arena units

    def __post_init__(self) -> None:
        if self.steps < 1 or self.dt <= 0 or self.process_noise < 0:
            raise ValueError("steps must be >= 1, dt > 0 and process_noise >= 0")
        for name in ("alignment_range", "cohesion_range", "separation_range", "cruise_range",
                     "initial_speed_range", "kick_fraction_range", "kick_speed_range"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must satisfy 0 <= low <= high, got {(lo, hi)}")
        for name in ("nominal_gain_prob", "dropout_episode_prob", "dropout_max_fraction",
                     "rejoin_prob", "kick_episode_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if len(self.layout_weights) != len(LAYOUTS) or min(self.layout_weights) < 0 \
                or sum(self.layout_weights) <= 0:
            raise ValueError(f"layout_weights needs {len(LAYOUTS)} non-negative weights {LAYOUTS}")
        if self.n_avoid < 0 or self.kick_max_count < 1:
            raise ValueError("n_avoid must be >= 0 and kick_max_count >= 1")
        if not self.v_ref > 0 or not 0.0 <= self.task_switch_prob <= 1.0 or self.target_shift_max < 0:
            raise ValueError("v_ref must be > 0, task_switch_prob in [0, 1], target_shift_max >= 0")
        lo, hi = self.regime_switches
        if not 0 <= lo <= hi or self.regime_min_gap < 1:
            raise ValueError(f"regime_switches must satisfy 0 <= low <= high and regime_min_gap >= 1, "
                             f"got {self.regime_switches}, {self.regime_min_gap}")

    @classmethod
    def from_dict(cls, values: dict) -> "PointMassConfig":
        """Build from a mapping (lists become tuples); unknown keys are an error."""
        values = checked_fields(cls, values)
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})

    def to_dict(self) -> dict:
        """Plain-dict form (round-trips through from_dict)."""
        return asdict(self)
