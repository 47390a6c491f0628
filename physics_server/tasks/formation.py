"""Formation task: each robot is assigned one slot of a formation shape.

Shapes (unit spacing, then scaled, rotated and placed at random per episode): ``line``,
``wedge`` (a V), ``circle``, ``grid``. Only shapes that fit inside the arena with a slot spacing
of at least FORMATION_MIN_SPACING are drawn (large swarms get a grid). Slots are assigned to
robots by a minimum total squared distance matching from the start positions
(scipy ``linear_sum_assignment``).

The target tasks (formation, coverage) share: task vector q_i = target_i - p_i (normalised
arena units) and score = 1 - mean_i min(|q_i| / D_TASK, 1) over active robots.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

D_TASK: float = 0.25
"""Distance (arena units) at which a robot's target-task score reaches 0."""
FORMATION_SPACING: float = 0.08
"""Preferred slot spacing, arena units (0.8 m, above the separation radius)."""
FORMATION_MIN_SPACING: float = 0.06
"""Smallest slot spacing a drawn shape may use (the separation radius)."""
PLACEMENT_BOX: tuple[float, float] = (0.1, 0.9)
"""Targets are placed inside this square band of the arena."""


def target_task_vectors(pos: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """q = target - position, [..., N, 2] (targets [N, 2] or [..., N, 2])."""
    return (np.asarray(targets) - np.asarray(pos)).astype(np.float64)


def target_score(task_vec: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """1 - mean over weighted robots of min(|q_i| / D_TASK, 1) -> [...] in [0, 1]."""
    closeness = 1.0 - np.minimum(np.linalg.norm(task_vec, axis=-1) / D_TASK, 1.0)  # [..., N]
    weight = np.asarray(weight, dtype=np.float64)
    return (closeness * weight).sum(axis=-1) / np.maximum(weight.sum(axis=-1), 1.0)


def assign_slots(start_pos: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """Targets [N, 2]: slots [N, 2] matched to start_pos [N, 2] minimising total squared distance."""
    cost = ((start_pos[:, None, :] - slots[None, :, :]) ** 2).sum(axis=-1)  # [N, N]
    rows, cols = linear_sum_assignment(cost)
    targets = np.empty_like(slots)
    targets[rows] = slots[cols]
    return targets


def place_in_box(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Translate points [N, 2] (centred) to a random spot that keeps them inside PLACEMENT_BOX."""
    lo, hi = PLACEMENT_BOX
    half = np.abs(points).max(axis=0)  # [2]
    low, high = lo + half, hi - half  # [2]
    centre = np.where(low < high, rng.uniform(np.minimum(low, high), np.maximum(low, high)),
                      0.5)  # [2]
    return np.clip(points + centre, lo, hi)


def _shape_units(shape: str, n: int) -> np.ndarray:
    """Slot offsets [N, 2] of a shape in units of the slot spacing, centred at the origin."""
    i = np.arange(n, dtype=np.float64)
    if shape == "line":
        pts = np.stack([np.zeros(n), i - (n - 1) / 2], axis=-1)
    elif shape == "wedge":
        arm = np.ceil(i / 2.0)  # 0, 1, 1, 2, 2, ...
        side = np.where(i % 2 == 1, 1.0, -1.0)
        pts = np.stack([-arm * np.cos(np.pi / 6), side * arm * np.sin(np.pi / 6) * 2], axis=-1)
    elif shape == "circle":
        radius = max(n / (2 * np.pi), 0.5)
        ang = 2 * np.pi * i / n
        pts = radius * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    elif shape == "grid":
        cols = int(np.ceil(np.sqrt(n)))
        pts = np.stack([i % cols, i // cols], axis=-1).astype(np.float64)
    else:
        raise ValueError(f"unknown formation shape {shape!r}")
    return pts - pts.mean(axis=0)


FORMATION_SHAPES: tuple[str, ...] = ("line", "wedge", "circle", "grid")


@dataclass(frozen=True)
class FormationTask:
    """Each robot goes to its assigned slot of a random formation shape."""

    name: str = "formation"
    task_gain_range: tuple[float, float] = (0.3, 1.2)
    has_targets: bool = True

    def formation_slots(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Slots [N, 2] of a random shape that fits, spaced, rotated and placed in the arena."""
        box = PLACEMENT_BOX[1] - PLACEMENT_BOX[0]
        fitting = []
        for shape in FORMATION_SHAPES:
            units = _shape_units(shape, n)
            extent = np.sqrt(2.0) * np.abs(units).max()  # worst case over rotations
            spacing = min(FORMATION_SPACING, box / max(2.0 * extent, 1e-9))
            if spacing >= FORMATION_MIN_SPACING:
                fitting.append((units, spacing))
        if not fitting:  # very large swarms: densest grid
            units = _shape_units("grid", n)
            fitting.append((units, box / (2.0 * np.sqrt(2.0) * np.abs(units).max())))
        units, spacing = fitting[int(rng.integers(len(fitting)))]
        ang = rng.uniform(0.0, 2 * np.pi)
        rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        return place_in_box(units @ rot.T * spacing, rng)

    def assign_targets(self, start_pos: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Formation slots [N, 2] matched to the start positions [N, 2]."""
        return assign_slots(start_pos, self.formation_slots(len(start_pos), rng))

    def task_vectors(self, pos: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Displacement to the assigned slot [..., N, 2]."""
        return target_task_vectors(pos, targets)

    def score(self, vel: np.ndarray, task_vec: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """1 - mean clipped normalised distance to the slots -> [...]."""
        return target_score(task_vec, weight)
