"""The constant probe: the floor a probe's accuracy is read against.

A probe that reads no feature predicts a constant: the ridge intercept, the mean label over the
rows (every active robot of every window) of the labelled episodes of one (budget, draw). A probe
that does no better than it has read nothing from its features. It is scored through the probes'
own pipeline (``score_run`` on zero-width features), so its rows, draws, endpoints and task
balancing are exactly theirs. Every robot predicts the same value, so its agreement error is 0 and
only its accuracy is reported. It depends on the dataset and the protocol, never on a run.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from training.eval.cohort import run_summary
from training.eval.pipeline import EvalConfig, PredictionSource, RunScores, WindowPredictionsLike, score_run


@dataclass(frozen=True)
class _Featureless:
    """One episode's windows with zero-width features: labels, active robots and task only."""

    z_hat: np.ndarray  # [W, N, 0]
    h: np.ndarray  # [W, N, 0]
    active: np.ndarray  # [W, N] bool
    labels: np.ndarray  # [W, Q]
    task: str


class _FeaturelessSource:
    """``source`` with every feature dropped, so each probe fitted on it is its intercept."""

    def __init__(self, source: PredictionSource):
        self.source = source

    def episodes(self, split: str) -> Sequence[Any]:
        return self.source.episodes(split)

    def predict(self, split: str, position: int) -> WindowPredictionsLike:
        pred = self.source.predict(split, position)
        active = np.asarray(pred.active, dtype=bool)  # [W, N]
        empty = np.zeros(active.shape + (0,), dtype=np.float32)  # [W, N, 0]
        return _Featureless(z_hat=empty, h=empty, active=active, labels=np.asarray(pred.labels), task=pred.task)


def constant_probe_scores(source: PredictionSource, cfg: EvalConfig, scales: np.ndarray) -> RunScores:
    """Episode endpoints of the constant probe of every (budget, draw), for every family of ``cfg``.

    ``source`` needs to give only labels and active robots (``training.predict.label_windows``);
    any features it gives are dropped. Whatever ``cfg`` says of the probe family or the ridge alpha,
    a constant has no feature to map or shrink. Both feature kinds of the result hold the same values."""
    featureless = dataclasses.replace(cfg, probe_features="linear", ridge_alpha_grid=())
    return score_run(_FeaturelessSource(source), featureless, scales)


def constant_probe_summary(scores: RunScores, cfg: EvalConfig, kept: Sequence[int] | None = None,
                           quantity_weights: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """``family|'equal_weighted' -> {by_budget_draw, by_budget, auc, per_quantity_*}`` of the constant
    probe's accuracy, reduced exactly as a run's (``training.eval.cohort.run_summary``)."""
    summary = run_summary(scores, cfg, kept, quantity_weights)
    for kind in summary:  # a constant agrees with itself: anything else is a bug in the pipeline
        for family, entry in summary[kind]["agr"].items():
            if not np.allclose(entry["per_quantity_auc"], 0.0, atol=1e-12):
                raise AssertionError(f"constant probe has non-zero agreement error on {family}")
    return summary["z"]["acc"]
