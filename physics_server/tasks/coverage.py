"""Coverage task: robots are assigned spread-out targets covering a random region.

The region is a random axis-aligned rectangle (sides COVERAGE_SIDE_RANGE of the arena) inside
the placement box; it is split into a cols x rows grid with at least N cells, N distinct cells
are drawn and each target is jittered inside its cell (+-COVERAGE_JITTER of a cell). Targets
are matched to robots by minimum total squared distance. Task vector and score as formation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from physics_server.tasks.formation import (PLACEMENT_BOX, assign_slots, target_score,
                                            target_task_vectors)

COVERAGE_SIDE_RANGE: tuple[float, float] = (0.4, 0.8)
"""Side length range (arena units) of the covered rectangle."""
COVERAGE_JITTER: float = 0.25
"""Jitter of a target inside its grid cell, as a fraction of the cell size."""


@dataclass(frozen=True)
class CoverageTask:
    """Robots spread over a random rectangle, one jittered grid cell each."""

    name: str = "coverage"
    task_gain_range: tuple[float, float] = (0.3, 1.2)
    has_targets: bool = True

    def coverage_points(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """N spread-out targets [N, 2] over a random rectangle."""
        lo, hi = PLACEMENT_BOX
        sides = rng.uniform(*COVERAGE_SIDE_RANGE, size=2)  # [2]
        origin = rng.uniform(lo, hi - sides)  # [2]
        cols = max(1, int(np.ceil(np.sqrt(n * sides[0] / sides[1]))))
        rows = int(np.ceil(n / cols))
        cells = rng.choice(cols * rows, size=n, replace=False)  # [N]
        cell = np.stack([cells % cols, cells // cols], axis=-1).astype(np.float64)  # [N, 2]
        jitter = rng.uniform(-COVERAGE_JITTER, COVERAGE_JITTER, size=(n, 2))  # [N, 2]
        frac = (cell + 0.5 + jitter) / np.array([cols, rows])  # [N, 2] in (0, 1)
        return origin + frac * sides

    def assign_targets(self, start_pos: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Coverage targets [N, 2] matched to the start positions [N, 2]."""
        return assign_slots(start_pos, self.coverage_points(len(start_pos), rng))

    def task_vectors(self, pos: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Displacement to the assigned target [..., N, 2]."""
        return target_task_vectors(pos, targets)

    def score(self, vel: np.ndarray, task_vec: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """1 - mean clipped normalised distance to the targets -> [...]."""
        return target_score(task_vec, weight)
