"""Flocking task: every robot's desired heading is (1, 0); no targets."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from physics_server.flocking import V_CRUISE

HEADING = np.array([1.0, 0.0])
"""Desired heading of the flocking task (normalised frame)."""


@dataclass(frozen=True)
class FlockingTask:
    """Flocking along +x. Score: mean over active robots of clip(v_i . (1,0) / V_CRUISE, 0, 1)
    (progress along the desired heading relative to the cruise speed)."""

    name: str = "flocking"
    task_gain_range: tuple[float, float] = (0.0, 0.5)
    has_targets: bool = False

    def assign_targets(self, start_pos: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """No targets: NaN [N, 2]."""
        return np.full(start_pos.shape, np.nan)

    def task_vectors(self, pos: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """(1, 0) for every robot -> [..., N, 2]."""
        return np.broadcast_to(HEADING, pos.shape).copy()

    def score(self, vel: np.ndarray, task_vec: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """Mean clipped progress along the task heading -> [...] in [0, 1]."""
        q_norm = np.linalg.norm(task_vec, axis=-1, keepdims=True)  # [..., N, 1]
        q_unit = task_vec / np.maximum(q_norm, 1e-9)  # [..., N, 2]
        progress = np.clip((vel * q_unit).sum(axis=-1) / V_CRUISE, 0.0, 1.0)  # [..., N]
        weight = np.asarray(weight, dtype=np.float64)
        return (progress * weight).sum(axis=-1) / np.maximum(weight.sum(axis=-1), 1.0)
