"""Robot controllers: one robot's sensed state -> its acceleration command, by name.

A controller runs inside a robot process on what that robot senses (``codec.State``: its own
observation and the locally sensed offsets of its neighbours and of nearby robots), so it is
decentralised by construction. The robot publishes the command *before* its agent step, so the
server's physics overlaps the agent step; a controller in ``CONTROLLERS`` therefore reads the state
only.

``PlannedFlocking`` (``--controller cs-jepa | future-recon``) also reads the robot's own memory: at
every replanning step it scores its plans on the memory of that step's agent step and holds the
best plan's law gains until the next one, so the robot sends that step's command after its agent
step (docs/runtime_planning.md).

Add a controller: a class with ``command(state)``, one entry in ``CONTROLLERS``;
``tests/test_controllers.py`` runs every entry (docs/extending.md).
"""

from __future__ import annotations

import time
from typing import Callable, Protocol

import numpy as np

from physics_server.flocking import NOMINAL_GAINS, FlockingGains, flocking_acceleration
from physics_server.observation import ACTIVE_CHANNEL, TASK_CHANNELS, VELOCITY_CHANNELS


class Controller(Protocol):
    """What a robot process needs of its controller."""

    def command(self, state) -> np.ndarray:
        """Acceleration command float32 [2] (normalised units per second) for ``state``; finite,
        norm at most ``physics_server.flocking.A_MAX``, zero for an inactive robot (active bit
        ``obs[ACTIVE_CHANNEL]`` = 0).
        One instance serves a robot for the whole run (every episode) and is first called once on
        a synthetic warm-up state, so a stateful controller must reset on ``state.step == 0``."""


def law_command(state, gains: FlockingGains) -> np.ndarray:
    """The flocking law with ``gains`` on what ``state`` senses -> float32 [2]; zero if inactive."""
    obs = state.obs  # [obs_width]
    if obs[ACTIVE_CHANNEL] < 0.5:
        return np.zeros(2, dtype=np.float32)
    k, m = len(state.neighbors), len(state.avoid_rel_pos)
    acc = flocking_acceleration(state.rel_pos, state.rel_vel, np.ones(k, dtype=bool),
                                obs[VELOCITY_CHANNELS], obs[TASK_CHANNELS], gains,
                                avoid_rel_pos=state.avoid_rel_pos if m else None,
                                avoid_mask=np.ones(m, dtype=bool) if m else None)
    return np.asarray(acc, dtype=np.float32)  # [2]


class NominalFlocking:
    """The nominal flocking law (``physics_server.flocking``) with the paper's gains on the locally
    sensed neighbour offsets; separation uses the physically sensed nearby robots. An inactive
    robot (active bit 0) commands zero."""

    def command(self, state) -> np.ndarray:
        return law_command(state, NOMINAL_GAINS)


class PlannedFlocking:
    """Receiver-local closed-loop planning: the flocking law with the gains of the plan this robot
    chose last (``physics_server.branches.PlanGrid.gains``).

    ``plan(h, step)`` at every step with ``replans_at(step)`` (0, R, 2R, ... for R =
    ``replan_every``) scores every plan on the robot's own memory ``h [1, 1, memory_width]`` with
    one batch-P ``planner.choose`` call and holds the best one; ``command(state)`` flies the held
    plan. A step the robot skips (no agent step, so no new memory) plans nothing: the held plan
    stays until the next replanning step. Each episode starts from the zero plan (the nominal
    law), which only a skipped step 0 ever flies. Nothing here is pooled or sent.
    """

    def __init__(self, planner, grid, replan_every: int):
        if not isinstance(replan_every, int) or isinstance(replan_every, bool) or replan_every < 1:
            raise ValueError(f"replan_every must be a positive int, got {replan_every!r}")
        if planner.n_plans != grid.n_plans:
            raise ValueError(f"the planner scores {planner.n_plans} plans, its grid has {grid.n_plans}")
        self.planner, self.grid, self.replan_every = planner, grid, replan_every
        self._gains = [grid.gains(p) for p in range(grid.n_plans)]  # plan -> FlockingGains
        self.plan_ms: list[float] = []  # wall time of each choice
        self.start_episode()

    def start_episode(self) -> None:
        self.plan_index = self.grid.zero_plan

    def replans_at(self, step: int) -> bool:
        return step >= 0 and step % self.replan_every == 0

    def plan(self, h) -> tuple[int, np.ndarray]:
        """Choose on memory ``h`` [1, 1, memory_width] -> (plan index, scores float32 [P]); held."""
        import torch

        t0 = time.perf_counter()
        with torch.inference_mode():
            index, scores = self.planner.choose(h)  # [1, 1], [1, 1, P]
        self.plan_index = int(index[0, 0])
        self.plan_ms.append(1e3 * (time.perf_counter() - t0))
        return self.plan_index, scores[0, 0].numpy().astype(np.float32)  # [P]

    def timing(self) -> dict:
        """Replans made and the wall time of a choice (ms: p50, p99, max) for the robot's stats."""
        ms = np.asarray(self.plan_ms, dtype=np.float64)
        return {"replans": int(ms.size), "plan_ms": None if not ms.size else
                {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}}

    def command(self, state) -> np.ndarray:
        return law_command(state, self._gains[self.plan_index])


CONTROLLERS: dict[str, Callable[[], Controller]] = {"nominal": NominalFlocking}
"""Registry: ``swarm-run --controller NAME`` -> a factory of that robot controller (state only)."""
PLANNER_CONTROLLERS: tuple[str, ...] = ("cs-jepa", "future-recon")
"""``--controller`` names that fly a learned planner (``PlannedFlocking``) of that training method."""
CONTROLLER_NAMES: tuple[str, ...] = (*CONTROLLERS, *PLANNER_CONTROLLERS)
DEFAULT_CONTROLLER = "cs-jepa"
"""``swarm-run``'s controller when neither ``--controller`` nor ``--agent`` is given (the shipped
CS-JEPA planner); with ``--agent`` alone, the controller follows the file (run_cli)."""
