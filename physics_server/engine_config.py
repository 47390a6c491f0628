"""Configuration of the bus-free world engine (``physics_server.server.SwarmEngine``).

Contract: docs/contracts.md, section "Physics server engine".
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

from physics_server import graphs
from physics_server.crazyflie import params as cf
from physics_server.tasks import get_task
from physics_server.units import ARENA_SIDE_M, DT, V_MAX
from physics_server.worlds import DEFAULT_WORLD, get_world
from swarm_common.strict_keys import checked_fields

_RATE_TOL = 1e-9
_FIELD_TYPES = {"int": numbers.Integral, "float": numbers.Real, "bool": bool, "str": str}


@dataclass(frozen=True)
class EngineConfig:
    """World-engine settings; defaults are the paper's closed-loop settings.

    ``seed`` is the run seed; ``reset(episode_seed)`` draws an episode from (seed, episode_seed).
    ``v_max`` is in normalised velocity units, ``arena_side_m`` / ``v_ref`` define the frame.
    """

    n_robots: int
    task: str = "flocking"
    graph: str = "small_world"
    physics_hz: int = 240
    control_hz: int = 40
    model_dt: float = DT
    altitude_m: float = 1.0
    seed: int = 0
    arena_side_m: float = ARENA_SIDE_M
    v_ref: float = get_world(DEFAULT_WORLD).v_ref  # the speed scale the default world's models learn
    layout_spacing: float = get_world(DEFAULT_WORLD).pointmass.layout_spacing  # start grid pitch, arena units
    v_max: float = V_MAX
    walls: bool = True
    drag: bool = True
    landing_speed_mps: float = 0.5
    gui: bool = False

    def __post_init__(self) -> None:
        for f in fields(self):  # types first, so a wrong type is one clear error, not a TypeError below
            value, want = getattr(self, f.name), _FIELD_TYPES[f.type]
            if not isinstance(value, want) or (isinstance(value, bool) and f.type != "bool"):
                raise ValueError(f"engine config {f.name} must be {f.type}, got {value!r}")
        if self.n_robots < 2:
            raise ValueError(f"n_robots must be >= 2, got {self.n_robots}")
        if self.physics_hz <= 0 or self.control_hz <= 0 or not self.model_dt > 0:
            raise ValueError("physics_hz, control_hz and model_dt must be positive")
        if self.physics_hz % self.control_hz:
            raise ValueError(f"physics_hz {self.physics_hz} is not a whole multiple of control_hz {self.control_hz}")
        ticks = self.model_dt * self.control_hz
        if abs(ticks - round(ticks)) > _RATE_TOL or round(ticks) < 1:
            raise ValueError(f"model_dt {self.model_dt} s is not a whole number of control ticks "
                             f"at {self.control_hz} Hz")
        if not (self.altitude_m > 2 * cf.COLLISION_HEIGHT and self.arena_side_m > 0 and self.v_ref > 0
                and self.v_max > 0 and self.landing_speed_mps > 0 and self.layout_spacing > 0):
            raise ValueError("altitude_m, arena_side_m, v_ref, v_max, landing_speed_mps and layout_spacing must be positive "
                             "(altitude above the airframe)")
        get_task(self.task)  # unknown names -> ValueError listing the known ones
        kind = graphs.get_graph(self.graph)
        if not kind.dynamic:  # e.g. the small world needs N >= 5: fail at configuration time
            kind.build(self.n_robots, np.random.default_rng(0))

    @classmethod
    def from_dict(cls, values: Mapping) -> "EngineConfig":
        """Build a config from a mapping; unknown keys are an error."""
        return cls(**checked_fields(cls, values, what="engine config"))

    @property
    def physics_steps_per_tick(self) -> int:
        """Physics steps per control tick (6 at 240/40)."""
        return self.physics_hz // self.control_hz

    @property
    def ticks_per_model_step(self) -> int:
        """Control ticks per model step (4 at 40 Hz, 0.1 s)."""
        return int(round(self.model_dt * self.control_hz))

    @property
    def mps_per_unit(self) -> float:
        """Metres per second of one normalised velocity unit."""
        return self.v_ref * self.arena_side_m
