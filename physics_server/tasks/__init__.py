"""Task registry: ``flocking``, ``formation``, ``coverage`` (one module each).

A task decides each robot's target (``assign_targets``), its task vector in the observation
(``task_vectors``), the range of the task gain of the flocking law, and the ``score`` used as the
``task_score`` collective quantity. Targets are fixed per episode (the simulator may translate
them as a perturbation).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from physics_server.tasks.coverage import CoverageTask
from physics_server.tasks.flocking import FlockingTask
from physics_server.tasks.formation import FormationTask


class Task(Protocol):
    """What every registered task provides."""

    name: str
    task_gain_range: tuple[float, float]
    has_targets: bool

    def assign_targets(self, start_pos: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Targets [N, 2] for robots starting at start_pos [N, 2] (NaN when the task has none)."""

    def task_vectors(self, pos: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Task vectors [..., N, 2] at positions pos [..., N, 2]."""

    def score(self, vel: np.ndarray, task_vec: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """Task score [...] in [0, 1] over robots weighted by weight [..., N] (active mask)."""


TASKS: dict[str, Task] = {t.name: t for t in (FlockingTask(), FormationTask(), CoverageTask())}
TASK_NAMES: tuple[str, ...] = tuple(TASKS)


def get_task(name: str) -> Task:
    """Look up a task by name; unknown name -> ValueError listing the known names."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASK_NAMES)}") from None

