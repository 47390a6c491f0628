"""Evaluate stage-1 runs: per-run probe scores (cached) -> the results dict of ``swarm-eval``.

Per run, every episode is predicted once (``PredictionSource``), never held together with other
episodes:

1. label pool: each episode used by any draw adds its active-robot rows' sufficient statistics to
   the accumulator of every (draw, budget) subset that contains it; one ridge probe is then fitted
   per (feature kind, budget, draw) -- ``z`` = the 1105-D Z_hat(t+4), ``h`` = the matched 64-D h_t;
2. each evaluation family: every episode is decoded by all probes at once and reduced to episode
   endpoints ``acc/agr [F, K, D, Q]`` (kind, budget, draw, quantity).

``training.eval.cohort.summarise_runs`` turns the per-run scores of paired seeds into AUCs,
deltas and statistics.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from swarm_common.strict_keys import checked_fields
from training.eval.alpha_selection import fit_ridge_per_quantity, fold_of, select_alphas
from training.eval.budgets import LabelDraw, draw_label_subsets, union_of_draws
from training.eval.endpoints import episode_endpoints, log_budget_weights
from training.eval.feature_maps import PROBE_FEATURES, RandomFourierFitter, RandomFourierMap
from training.eval.probes import RidgeStats, episode_stats, fit_ridge

FEATURE_KINDS = ("z", "h")  # z: Z_hat(t+4) tokens (1105-D); h: recurrent memory h_t (64-D)
FAMILIES = ("id_test", "ring", "mutual_knn", "size_ood")
QUANTITY_SCALINGS = ("fixed", "label_variance")  # fixed: the paper's scales s_d (equation 8)
SELECTION_SPLIT = "model_selection"  # stage 0 and stage 1 select their checkpoint on it, nothing else reads it


class EvalConfigError(ValueError):
    """An evaluation config value or key is invalid (one-line message)."""


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation protocol; defaults are the paper's (``Label efficiency and endpoints``).

    ``window_stride`` 1 scores every window: episodes are streamed one at a time, so the largest
    episode (N = 108: 181 x 108 x 1105 float32 = 86 MB of Z_hat) is the peak, not the split.
    ``exclude_quantities`` (names; default none, the paper's ten) leaves collective quantities out
    of the endpoints' mean over d -- a sensitivity analysis, not the paper's protocol. Scores are
    cached per quantity, so it reuses every cached run. ``probe_features`` ``random_fourier``
    (default ``linear``, the paper's) puts ``fourier_features`` random Fourier features of an RBF
    kernel in front of the same ridge (``training.eval.feature_maps``; ``fourier_seed`` draws
    them) -- a sensitivity analysis of the probe family, not the paper's protocol.
    ``quantity_scaling`` ``label_variance`` (default ``fixed``, the paper's equation 8) divides every
    quantity's E_acc and E_agr term by the variance of its scored labels (the mean of the families'
    variances, the same in every family) instead of weighing it by the fixed scales, so each quantity
    counts by how well it is predicted relative to its spread -- a sensitivity analysis of the fixed
    scales, not the paper's protocol. It reweights cached scores and reuses every cached run.
    ``ridge_alpha_grid`` (default empty: the fixed ``ridge_alpha``, the paper's) lets every probe
    choose, per quantity, the alpha of the grid with the smallest held-out error in ``cv_folds``-fold
    cross-validation over its own labelled episodes, grouped by episode
    (``training.eval.alpha_selection``) -- a sensitivity analysis of the fixed alpha, not the
    paper's protocol; ``ridge_alpha`` is then unused.
    """

    ridge_alpha: float = 1e-3
    budgets: tuple[int, ...] = (6, 12, 24)
    auc_weights: tuple[float, ...] | None = None  # None: the log-budget trapezoid of ``budgets``
    n_draws: int = 5
    draw_seed: int = 0
    label_split: str = "train"
    families: tuple[str, ...] = FAMILIES
    window_stride: int = 1
    n_bootstrap: int = 10_000
    confidence: float = 0.95
    stats_seed: int = 0
    exclude_quantities: tuple[str, ...] = ()
    probe_features: str = "linear"
    fourier_features: int = 1024
    fourier_seed: int = 0
    quantity_scaling: str = "fixed"
    ridge_alpha_grid: tuple[float, ...] = ()
    cv_folds: int = 3

    def __post_init__(self) -> None:
        _check_number("ridge_alpha", self.ridge_alpha)
        if self.ridge_alpha <= 0:
            raise EvalConfigError(f"ridge_alpha must be > 0, got {self.ridge_alpha}")
        for value in self.budgets:
            _check_integer("budgets", value)
        if not self.budgets or list(self.budgets) != sorted(set(self.budgets)) or min(self.budgets) < 1:
            raise EvalConfigError(f"budgets must be increasing positive integers, got {list(self.budgets)}")
        if self.auc_weights is None:  # the paper's AUC for whatever budgets are set
            object.__setattr__(self, "auc_weights", log_budget_weights(self.budgets))
        for value in self.auc_weights:
            _check_number("auc_weights", value)
            if value < 0:
                raise EvalConfigError(f"auc_weights must be >= 0, got {list(self.auc_weights)}")
        if len(self.budgets) != len(self.auc_weights) or not np.isclose(sum(self.auc_weights), 1.0):
            raise EvalConfigError("need one AUC weight per budget, summing to 1")
        for key in ("n_draws", "window_stride", "n_bootstrap", "fourier_features"):
            _check_integer(key, getattr(self, key), minimum=1)
        for key in ("draw_seed", "stats_seed", "fourier_seed"):
            _check_integer(key, getattr(self, key), minimum=0)  # numpy refuses negative seeds, late
        _check_number("confidence", self.confidence)
        if not 0.0 < self.confidence < 1.0:
            raise EvalConfigError(f"confidence must be in (0, 1), got {self.confidence}")
        if not isinstance(self.label_split, str) or not self.label_split:
            raise EvalConfigError(f"label_split must be a split name, got {self.label_split!r}")
        if not self.families:
            raise EvalConfigError("families must not be empty")
        if not all(isinstance(f, str) and f for f in self.families) or len(set(self.families)) != len(self.families):
            raise EvalConfigError(f"families must be distinct split names, got {list(self.families)}")
        # Leakage: a probe scored on the episodes it was fitted on, or on the split that selected
        # the checkpoint, measures nothing the paper's protocol measures.
        if self.label_split in self.families:
            raise EvalConfigError(f"label_split {self.label_split!r} is also a scored family: the probe "
                                  "would be scored on its own training episodes")
        if SELECTION_SPLIT in (self.label_split, *self.families):
            raise EvalConfigError(f"the {SELECTION_SPLIT} split selects the checkpoint; it is never "
                                  "labelled or scored")
        if not all(isinstance(q, str) for q in self.exclude_quantities):
            raise EvalConfigError(f"exclude_quantities must be quantity names, got {list(self.exclude_quantities)}")
        if len(set(self.exclude_quantities)) != len(self.exclude_quantities):
            raise EvalConfigError(f"exclude_quantities lists a name twice: {list(self.exclude_quantities)}")
        if self.probe_features not in PROBE_FEATURES:
            raise EvalConfigError(f"probe_features must be one of {', '.join(PROBE_FEATURES)}, "
                                  f"got {self.probe_features!r}")
        for value in self.ridge_alpha_grid:
            _check_number("ridge_alpha_grid", value)
        grid = list(self.ridge_alpha_grid)
        if grid and (grid != sorted(set(grid)) or grid[0] <= 0):
            raise EvalConfigError(f"ridge_alpha_grid must be increasing positive numbers, got {grid}")
        _check_integer("cv_folds", self.cv_folds, minimum=2)
        if grid and self.cv_folds > min(self.budgets):
            raise EvalConfigError(f"cv_folds {self.cv_folds} exceeds the smallest label budget "
                                  f"{min(self.budgets)}: a fold would have no episode")
        if self.quantity_scaling not in QUANTITY_SCALINGS:
            raise EvalConfigError(f"quantity_scaling must be one of {', '.join(QUANTITY_SCALINGS)}, "
                                  f"got {self.quantity_scaling!r}")

    def kept_quantities(self, names: Sequence[str]) -> list[int]:
        """Indices into ``names`` of the quantities the endpoints average over; an unknown excluded
        name, or excluding all of them, is an ``EvalConfigError``."""
        unknown = sorted(set(self.exclude_quantities) - set(names))
        if unknown:
            raise EvalConfigError(f"exclude_quantities: unknown quantity {', '.join(unknown)} "
                                  f"(known: {', '.join(names)})")
        kept = [i for i, name in enumerate(names) if name not in self.exclude_quantities]
        if not kept:
            raise EvalConfigError("exclude_quantities leaves no quantity to evaluate")
        return kept

    def protocol_deviations(self) -> list[str]:
        """``"field = value (paper: default)"`` for every field that departs from the paper's protocol
        (the defaults); the two seeds are not part of the protocol. Empty for the paper preset."""
        paper = EvalConfig().to_dict()
        return [f"{key} = {_setting(value)} (paper: {_setting(paper[key])})"
                for key, value in self._effective_dict().items()
                if key not in ("draw_seed", "stats_seed") and value != paper[key]]

    def _effective_dict(self) -> dict[str, Any]:
        """``to_dict`` without the settings that do nothing: the Fourier ones when the probe is
        linear, the cross-validation ones without an alpha grid, ``ridge_alpha`` with one."""
        d = self.to_dict()
        if self.probe_features == "linear":
            for key in ("fourier_features", "fourier_seed"):
                d.pop(key)
        for key in (("ridge_alpha_grid", "cv_folds") if not self.ridge_alpha_grid else ("ridge_alpha",)):
            d.pop(key)
        return d

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "EvalConfig":
        """Strict constructor: unknown keys are an ``EvalConfigError``."""
        data = checked_fields(cls, data, what="eval config", error=EvalConfigError)
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**values)

    def run_cache_key(self) -> dict[str, Any]:
        """The fields that change a run's per-episode scores (statistics settings excluded). A linear
        probe with a fixed alpha leaves the probe-feature and cross-validation fields out, so its key
        equals the key before they existed (caches stay valid)."""
        d = self._effective_dict()
        for key in ("auc_weights", "n_bootstrap", "confidence", "stats_seed", "exclude_quantities",
                    "quantity_scaling"):
            d.pop(key)
        if self.probe_features == "linear":
            d.pop("probe_features")
        return d


def _check_number(key: str, value: Any) -> None:
    """``EvalConfigError`` unless ``value`` is a finite real number (NaN / inf pass every ``<``
    test and would fail late, far from the cause)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise EvalConfigError(f"{key} must be a finite number, got {value!r}")


def _check_integer(key: str, value: Any, minimum: int | None = None) -> None:
    """``EvalConfigError`` unless ``value`` is an integer (not a bool) >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise EvalConfigError(f"{key} must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        kind = "a non-negative integer" if minimum == 0 else f"an integer >= {minimum}"
        raise EvalConfigError(f"{key} must be {kind}, got {value}")


def _setting(value: Any) -> str:
    """A config value as written on the command line (``--set``): lists comma-separated."""
    if isinstance(value, (list, tuple)):
        return ",".join(map(_setting, value)) if value else "none"
    return f"{value:g}" if isinstance(value, float) else str(value)


def preset(name: str) -> EvalConfig:
    """``paper`` (defaults; ``paper-v1``, the protocol for world v1's data, is the same) or ``smoke``
    (12-episode smoke pool: budgets 2/4/8, 3 draws, stride 4)."""
    if name in ("paper", "paper-v1"):
        return EvalConfig()
    if name == "smoke":
        return EvalConfig(budgets=(2, 4, 8), n_draws=3, window_stride=4, n_bootstrap=2000)
    raise EvalConfigError(f"unknown eval preset {name!r} (choose from paper, paper-v1, smoke)")


class WindowPredictionsLike(Protocol):
    """What evaluation reads of ``training.predict.WindowPredictions``."""

    z_hat: np.ndarray  # [W, N, 1105]
    h: np.ndarray  # [W, N, 64]
    active: np.ndarray  # [W, N] bool
    labels: np.ndarray  # [W, 10]
    task: str


class PredictionSource(Protocol):
    """One run's view of the dataset: metadata per split and predictions per episode."""

    def episodes(self, split: str) -> Sequence[Any]:
        """Metadata list of ``split`` (objects with ``index``, ``task``, ``n_robots``)."""

    def predict(self, split: str, position: int) -> WindowPredictionsLike:
        """Predictions of the episode at ``position`` in ``split``'s metadata list."""


@dataclass
class RunScores:
    """Episode endpoints of one run: ``acc/agr[family]`` are ``[E, F, K, D, Q]``; with an alpha grid,
    ``alphas[kind]`` ``[K, D, Q]`` is the ridge alpha each probe chose."""

    tasks: dict[str, list[str]]
    acc: dict[str, np.ndarray]
    agr: dict[str, np.ndarray]
    alphas: dict[str, np.ndarray] | None = None


def make_draws(source: PredictionSource, cfg: EvalConfig) -> list[LabelDraw]:
    """The label draws of ``cfg`` over the label pool's metadata (labels are never read)."""
    return draw_label_subsets(source.episodes(cfg.label_split), cfg.budgets, cfg.n_draws, cfg.draw_seed)


FeatureMaps = dict[str, RandomFourierMap]  # kind -> map; empty for the linear probe


def _features(pred: WindowPredictionsLike, maps: FeatureMaps) -> dict[str, np.ndarray]:
    """Probe inputs of one episode per kind: [W, N, 1105] / [W, N, 64], or their mapped [W, N, M]."""
    raw = {"z": np.asarray(pred.z_hat), "h": np.asarray(pred.h)}
    return {kind: maps[kind](x) if kind in maps else x for kind, x in raw.items()}


def fit_feature_maps(source: PredictionSource, cfg: EvalConfig, draws: Sequence[LabelDraw]) -> FeatureMaps:
    """The probe feature maps of ``cfg`` for one run, fitted on the label pool's active-robot
    feature rows (the union of the draws, in index order; labels are not read). Empty for linear."""
    if cfg.probe_features == "linear":
        return {}
    metas = source.episodes(cfg.label_split)
    position_of = {int(m.index): pos for pos, m in enumerate(metas)}
    fitters = {kind: RandomFourierFitter(cfg.fourier_features, seed=cfg.fourier_seed * len(FEATURE_KINDS) + k)
               for k, kind in enumerate(FEATURE_KINDS)}
    for episode_index in union_of_draws(draws):  # one extra pass over the pool: nothing of it is held
        pred = source.predict(cfg.label_split, position_of[episode_index])
        active = np.asarray(pred.active, dtype=bool)  # [W, N]
        for kind, feats in _features(pred, {}).items():
            fitters[kind].add(feats[active])  # [R, D]
    return {kind: fitter.fit() for kind, fitter in fitters.items()}


def fit_probes(source: PredictionSource, cfg: EvalConfig, draws: Sequence[LabelDraw],
               progress: Callable[[str], None] | None = None,
               maps: FeatureMaps | None = None) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """Fit every (kind, budget, draw) probe on the (mapped) features; returns ``kind -> (weight
    [D_f, K*Dr*Q], bias [K*Dr*Q], alphas)``, ``alphas`` the ``[K, Dr, Q]`` ridge alphas chosen by
    cross-validation with an alpha grid, else None (the fixed ``ridge_alpha``)."""
    maps = maps or {}
    metas = source.episodes(cfg.label_split)
    position_of = {int(m.index): pos for pos, m in enumerate(metas)}
    n_folds = cfg.cv_folds if cfg.ridge_alpha_grid else 1  # one fold: nothing is held out
    fold = [fold_of(draw.order, n_folds) for draw in draws]  # per draw: episode -> fold
    stats: dict[str, list[list[list[RidgeStats]]]] = {}  # kind -> [K][Dr][fold]
    for episode_index in union_of_draws(draws):
        pred = source.predict(cfg.label_split, position_of[episode_index])
        active = np.asarray(pred.active, dtype=bool)  # [W, N]
        labels = np.asarray(pred.labels, dtype=np.float64)  # [W, Q]
        for kind, feats in _features(pred, maps).items():
            ep = episode_stats(feats, active, labels)
            if kind not in stats:
                stats[kind] = [[[RidgeStats.zeros(feats.shape[-1], labels.shape[-1]) for _ in range(n_folds)]
                                for _ in draws] for _ in cfg.budgets]
            for k, budget in enumerate(cfg.budgets):
                for d, draw in enumerate(draws):
                    if episode_index in draw.subsets[budget]:
                        stats[kind][k][d][fold[d][episode_index]].add(ep)
        if progress:
            progress(f"label pool episode {episode_index}")
    probes = {}
    for kind, per_budget in stats.items():
        fitted, chosen = [], []
        for row in per_budget:  # budget-major, then draws: the K*Dr order of the decoded columns
            for fold_stats in row:
                if not cfg.ridge_alpha_grid:
                    fitted.append(fit_ridge(fold_stats[0], cfg.ridge_alpha))
                    continue
                alphas = select_alphas(fold_stats, cfg.ridge_alpha_grid)  # [Q]
                total = fold_stats[0].copy()
                for other in fold_stats[1:]:
                    total.add(other)
                fitted.append(fit_ridge_per_quantity(total, alphas))
                chosen.append(alphas)
        weight = np.concatenate([p.weight for p in fitted], axis=1)  # [D_f, K*Dr*Q]
        bias = np.concatenate([p.bias for p in fitted])  # [K*Dr*Q]
        alphas_chosen = np.reshape(chosen, (len(cfg.budgets), len(draws), -1)) if chosen else None  # [K, Dr, Q]
        probes[kind] = (weight, bias, alphas_chosen)
    return probes


def score_run(source: PredictionSource, cfg: EvalConfig, scales: np.ndarray,
              progress: Callable[[str], None] | None = None) -> RunScores:
    """Fit all probes of one run on the label pool and score every evaluation family."""
    draws = make_draws(source, cfg)
    maps = fit_feature_maps(source, cfg, draws)
    probes = fit_probes(source, cfg, draws, progress, maps)
    n_budgets, n_draws = len(cfg.budgets), len(draws)
    tasks: dict[str, list[str]] = {}
    acc: dict[str, np.ndarray] = {}
    agr: dict[str, np.ndarray] = {}
    for family in cfg.families:
        metas = source.episodes(family)
        if not metas:
            raise EvalConfigError(f"evaluation split {family!r} has no episodes")
        fam_acc, fam_agr, fam_tasks = [], [], []
        for pos in range(len(metas)):
            pred = source.predict(family, pos)
            active = np.asarray(pred.active, dtype=bool)  # [W, N]
            labels = np.asarray(pred.labels, dtype=np.float64)  # [W, Q]
            w, n = active.shape
            q = labels.shape[-1]
            kind_acc, kind_agr = [], []
            for kind, feats in _features(pred, maps).items():
                weight, bias, _ = probes[kind]
                decoded = feats.reshape(w * n, feats.shape[-1]).astype(np.float64) @ weight + bias  # [W*N, K*Dr*Q]
                decoded = decoded.reshape(w, n, n_budgets, n_draws, q)  # [W, N, K, Dr, Q]
                e_acc, e_agr = episode_endpoints(decoded, active, labels, scales)  # [K, Dr, Q] each
                kind_acc.append(e_acc)
                kind_agr.append(e_agr)
            fam_acc.append(np.stack(kind_acc))  # [F, K, Dr, Q]
            fam_agr.append(np.stack(kind_agr))
            fam_tasks.append(str(metas[pos].task))  # the manifest's task is authoritative
            if progress:
                progress(f"{family} episode {pos + 1}/{len(metas)}")
        tasks[family] = fam_tasks
        acc[family] = np.stack(fam_acc)  # [E, F, K, Dr, Q]
        agr[family] = np.stack(fam_agr)
    alphas = {kind: a for kind, (_, _, a) in probes.items() if a is not None}
    return RunScores(tasks=tasks, acc=acc, agr=agr, alphas=alphas or None)
