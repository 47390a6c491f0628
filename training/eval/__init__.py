"""Label-efficiency evaluation: label draws, ridge probes, endpoints, statistics and reports.

The core works on plain numpy arrays shaped like ``training.predict.WindowPredictions``
(``z_hat [W, N, 1105]``, ``h [W, N, 64]``, ``active [W, N]``, ``labels [W, 10]``); see
docs/evaluation.md for the protocol and every formula.
"""

from training.eval.budgets import LabelDraw, draw_label_subsets, stratified_order, union_of_draws
from training.eval.endpoints import budget_auc, episode_endpoints, task_balanced_mean, window_endpoints
from training.eval.cohort import ScoredRun, summarise_runs
from training.eval.pipeline import EvalConfig, EvalConfigError, RunScores, preset, score_run
from training.eval.probes import RidgeProbe, RidgeStats, episode_stats, fit_ridge
from training.eval.statistics import PairedEffect, bootstrap_mean_ci, paired_effect, sign_flip_p_value

__all__ = [
    "LabelDraw", "draw_label_subsets", "stratified_order", "union_of_draws",
    "budget_auc", "episode_endpoints", "task_balanced_mean", "window_endpoints",
    "EvalConfig", "EvalConfigError", "RunScores", "ScoredRun", "preset", "score_run", "summarise_runs",
    "RidgeProbe", "RidgeStats", "episode_stats", "fit_ridge",
    "PairedEffect", "bootstrap_mean_ci", "paired_effect", "sign_flip_p_value",
]
