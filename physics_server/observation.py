"""Per-robot observation, OBS_DIM = 10 channels (docs/contracts.md).

| ch | meaning |
|----|---------|
| 0,1 | normalised world position x, y |
| 2,3 | normalised velocity vx, vy |
| 4,5 | task vector qx, qy |
| 6 | active bit (1.0 active, 0.0 inactive) |
| 7 | episode clock: always 0 |
| 8,9 | action channels: always 0 |

Inactive robots have an all-zero row.
"""

from __future__ import annotations

import numpy as np

OBS_DIM: int = 10
OBS_CHANNELS: tuple[str, ...] = ("x", "y", "vx", "vy", "qx", "qy", "active", "clock", "action0",
                                 "action1")
ACTIVE_CHANNEL: int = OBS_CHANNELS.index("active")
"""Channel of the active bit (1.0 active, 0.0 inactive)."""
POSITION_CHANNELS = slice(OBS_CHANNELS.index("x"), OBS_CHANNELS.index("y") + 1)
VELOCITY_CHANNELS = slice(OBS_CHANNELS.index("vx"), OBS_CHANNELS.index("vy") + 1)
TASK_CHANNELS = slice(OBS_CHANNELS.index("qx"), OBS_CHANNELS.index("qy") + 1)


def build_observation(pos: np.ndarray, vel: np.ndarray, task_vec: np.ndarray,
                      active: np.ndarray) -> np.ndarray:
    """Observation [..., N, 10] float32 from pos/vel/task_vec [..., N, 2] and active [..., N]."""
    active = np.asarray(active, dtype=bool)
    obs = np.zeros(active.shape + (OBS_DIM,), dtype=np.float32)  # [..., N, 10]
    obs[..., POSITION_CHANNELS] = pos
    obs[..., VELOCITY_CHANNELS] = vel
    obs[..., TASK_CHANNELS] = task_vec
    obs[..., ACTIVE_CHANNEL] = 1.0
    obs[~active] = 0.0
    return obs
