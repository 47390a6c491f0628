"""Checkpoint selection on the model-selection split (self-supervised loss only, never labels).

The selected epoch is the one with the lowest self-supervised loss on the ``model_selection``
split; ties keep the earlier epoch. The split-level loss is the window-count-weighted mean of the
per-batch losses, so it does not depend on how windows are cut into batches of equal size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import numpy as np
import torch


@dataclass
class SelectionState:
    """Best-so-far epoch and its model-selection loss (part of the resume state)."""

    best_epoch: int = -1
    best_loss: float = math.inf

    def update(self, epoch: int, loss: float) -> bool:
        """Record ``epoch``'s loss; True when it is the new best (strictly lower)."""
        if not math.isfinite(loss):
            return False
        if loss < self.best_loss:
            self.best_epoch, self.best_loss = int(epoch), float(loss)
            return True
        return False

    def to_dict(self) -> dict[str, Any]:
        return {"best_epoch": self.best_epoch, "best_loss": self.best_loss}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "SelectionState":
        return cls(int(data["best_epoch"]), float(data["best_loss"]))


def select_epoch(records: Iterable[dict[str, Any]], key: str = "selection_loss") -> int:
    """The epoch of the lowest ``key`` in per-epoch log records (ties -> earliest)."""
    state = SelectionState()
    for record in records:
        state.update(int(record["epoch"]), float(record[key]))
    if state.best_epoch < 0:
        raise ValueError(f"no finite {key} in the log records")
    return state.best_epoch


BatchLoss = Callable[[int, np.ndarray], dict[str, torch.Tensor]]


@torch.no_grad()
def evaluate_split_loss(batch_loss: BatchLoss, batches: Iterable[tuple[int, np.ndarray]]) -> dict[str, float]:
    """Window-weighted means of every loss component ``batch_loss(n_robots, ids)`` returns."""
    totals: dict[str, float] = {}
    n_windows = 0
    for n_robots, ids in batches:
        parts = batch_loss(n_robots, ids)
        for name, value in parts.items():
            totals[name] = totals.get(name, 0.0) + float(value) * len(ids)
        n_windows += len(ids)
    return {name: total / max(n_windows, 1) for name, total in totals.items()}


__all__ = ["SelectionState", "select_epoch", "evaluate_split_loss"]
