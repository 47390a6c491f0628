"""Robot controllers: one robot's sensed state -> its acceleration command, by name.

A controller runs inside a robot process on what that robot senses (``codec.State``: its own
observation and the locally sensed offsets of its neighbours and of nearby robots), so it is
decentralised by construction. The robot publishes the command *before* its agent step, so the
server's physics overlaps the agent step; a controller therefore reads the state only (a planner
that reads the robot's own prediction would move the command after the agent step in
``RobotNode._act`` / ``_think``).

Add a controller: a class with ``command(state)``, one entry in ``CONTROLLERS``;
``tests/test_controllers.py`` runs every entry (docs/extending.md).
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from physics_server.flocking import flocking_acceleration
from physics_server.observation import ACTIVE_CHANNEL, TASK_CHANNELS, VELOCITY_CHANNELS


class Controller(Protocol):
    """What a robot process needs of its controller."""

    def command(self, state) -> np.ndarray:
        """Acceleration command float32 [2] (normalised units per second) for ``state``; finite,
        norm at most ``physics_server.flocking.A_MAX``, zero for an inactive robot (active bit
        ``obs[ACTIVE_CHANNEL]`` = 0).
        One instance serves a robot for the whole run (every episode) and is first called once on
        a synthetic warm-up state, so a stateful controller must reset on ``state.step == 0``."""


class NominalFlocking:
    """The nominal flocking law (``physics_server.flocking``) with the paper's gains on the locally
    sensed neighbour offsets; separation uses the physically sensed nearby robots. An inactive
    robot (active bit 0) commands zero."""

    def command(self, state) -> np.ndarray:
        obs = state.obs  # [obs_width]
        if obs[ACTIVE_CHANNEL] < 0.5:
            return np.zeros(2, dtype=np.float32)
        k, m = len(state.neighbors), len(state.avoid_rel_pos)
        acc = flocking_acceleration(state.rel_pos, state.rel_vel, np.ones(k, dtype=bool),
                                    obs[VELOCITY_CHANNELS], obs[TASK_CHANNELS],
                                    avoid_rel_pos=state.avoid_rel_pos if m else None,
                                    avoid_mask=np.ones(m, dtype=bool) if m else None)
        return np.asarray(acc, dtype=np.float32)  # [2]


CONTROLLERS: dict[str, Callable[[], Controller]] = {"nominal": NominalFlocking}
"""Registry: ``swarm-run --controller NAME`` -> a factory of that robot controller."""
