"""Early stopping on a plateau of the model-selection loss (stage 0's stopping rule).

The decision is a pure function of the per-epoch selection losses, so a resumed run, which
reloads its log, takes exactly the decisions of an uninterrupted one. An epoch *improves* when
its loss is below ``reference * (1 - min_delta)`` (``reference - min_delta * |reference|``), where
the reference is the loss of the last improving epoch (the first epoch starts it); the run stops
after ``patience`` epochs in a row without an improvement, or at ``max_epochs``. The kept epoch is
the lowest loss seen (ties: the earlier epoch), which may be a later, smaller-than-``min_delta``
improvement of the reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

PLATEAU, MAX_EPOCHS = "plateau", "max_epochs"


@dataclass(frozen=True)
class PlateauState:
    """Where the rule stands after the losses seen so far."""

    best_epoch: int  # lowest loss (ties: earliest); -1 before the first epoch
    best_loss: float
    reference_loss: float  # loss of the last improving epoch
    stale_epochs: int  # epochs since the last improving epoch


def plateau_state(losses: Sequence[float], min_delta: float) -> PlateauState:
    """The rule's state after ``losses`` (one per completed epoch, in order)."""
    best_epoch, best, reference, stale = -1, float("inf"), float("inf"), 0
    for epoch, loss in enumerate(losses):
        if loss < best:
            best_epoch, best = epoch, float(loss)
        if epoch == 0 or loss < reference - min_delta * abs(reference):
            reference, stale = float(loss), 0
        else:
            stale += 1
    return PlateauState(best_epoch, best, reference, stale)


def stop_reason(losses: Sequence[float], max_epochs: int, patience: int, min_delta: float) -> str | None:
    """``"plateau"`` once ``patience`` > 0 epochs in a row did not improve, ``"max_epochs"`` once
    ``max_epochs`` epochs ran, else None (go on)."""
    if patience > 0 and plateau_state(losses, min_delta).stale_epochs >= patience:
        return PLATEAU
    if len(losses) >= max_epochs:
        return MAX_EPOCHS
    return None


__all__ = ["PlateauState", "plateau_state", "stop_reason", "PLATEAU", "MAX_EPOCHS"]
