"""What the world engine hands out: one frame as the robots see it (``EngineView``) and the
per-model-step record of an episode (``EngineRecord``, saved as ``.npz``).

Contract: docs/contracts.md, section "Physics server engine".
"""

from __future__ import annotations

import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np


@dataclass
class EngineView:
    """One frame as the robots see it (see docs/contracts.md)."""

    model_step: int
    sim_time: float
    obs: np.ndarray  # [N, 10] float32
    active: np.ndarray  # [N] bool
    adjacency: np.ndarray  # [N, N] bool
    neighbors: list[np.ndarray]  # N x [k_i] int64
    rel_pos: list[np.ndarray]  # N x [k_i, 2] float32
    rel_vel: list[np.ndarray]  # N x [k_i, 2] float32
    sensed_rel_pos: np.ndarray  # [N, M, 2] float32, the M nearest active robots (separation input)
    sensed_mask: np.ndarray  # [N, M] bool


RECORD_FIELDS = ("positions", "velocities", "altitude_m", "commands", "active", "adjacency",
                 "task_vectors", "quantities", "utility", "targets")
"""The arrays of an ``EngineRecord`` (its fields, in order): what ``load`` requires."""
ABORTED_KEY = "aborted"
"""The episode file's text entry beside the arrays: why the episode ended early, or ""."""


@dataclass
class EngineRecord:
    """Per-model-step record of an episode (frame 0 = right after reset); shapes in the contract."""

    positions: np.ndarray  # [T, N, 2] float32
    velocities: np.ndarray  # [T, N, 2] float32
    altitude_m: np.ndarray  # [T, N] float32
    commands: np.ndarray  # [T, N, 2] float32
    active: np.ndarray  # [T, N] bool
    adjacency: np.ndarray  # [T, N, N] bool
    task_vectors: np.ndarray  # [T, N, 2] float32
    quantities: np.ndarray  # [T, 10] float32
    utility: np.ndarray  # [T] float32
    targets: np.ndarray  # [N, 2] float32

    def save(self, path, aborted: str = "") -> None:
        """Write the arrays to an ``.npz`` file (a path or a binary handle), with ``aborted``: why the
        episode ended early ("" when it ran to its end or is still running)."""
        np.savez(path, **asdict(self), **{ABORTED_KEY: np.array(aborted)})

    @classmethod
    def load(cls, path: str | Path) -> "EngineRecord":
        """Read a record written by ``save``; unreadable file or missing arrays -> ValueError."""
        try:
            data = np.load(path, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise ValueError("not an .npz archive")
            with data:
                arrays = {name: data[name] for name in data.files}
        except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{path}: cannot read engine record ({exc})") from None
        missing = [name for name in RECORD_FIELDS if name not in arrays]
        if missing:
            raise ValueError(f"{path}: not an engine record (missing {missing})")
        return cls(**{name: arrays[name] for name in RECORD_FIELDS})

    @staticmethod
    def aborted(path: str | Path) -> str:
        """Why the episode in the file at ``path`` ended early ("" if it did not, or if the file was
        written before the field existed)."""
        with np.load(path, allow_pickle=False) as data:
            return str(data[ABORTED_KEY]) if ABORTED_KEY in data.files else ""
