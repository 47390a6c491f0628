"""Evaluate stage-1 runs: per-run probe scores (cached) -> the results dict of ``swarm-eval``.

Per run, every episode is predicted once (``PredictionSource``), never held together with other
episodes:

1. label pool: each episode used by any draw adds its active-robot rows' sufficient statistics to
   the accumulator of every (draw, budget) subset that contains it; one ridge probe is then fitted
   per (feature kind, budget, draw) -- ``z`` = the 1105-D Z_hat(t+4), ``h`` = the matched 64-D h_t;
2. each evaluation family: every episode is decoded by all probes at once and reduced to episode
   endpoints ``acc/agr [F, K, D, Q]`` (kind, budget, draw, quantity).

``summarise_runs`` turns the per-run scores of paired seeds into AUCs, deltas and statistics.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from training.eval.budgets import LabelDraw, draw_label_subsets, union_of_draws
from training.eval.endpoints import episode_endpoints
from training.eval.feature_maps import PROBE_FEATURES, RandomFourierFitter, RandomFourierMap
from training.eval.probes import RidgeStats, episode_stats, fit_ridge

FEATURE_KINDS = ("z", "h")  # z: Z_hat(t+4) tokens (1105-D); h: recurrent memory h_t (64-D)
FAMILIES = ("id_test", "ring", "mutual_knn", "size_ood")
CACHE_FORMAT = 1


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
    """

    ridge_alpha: float = 1e-3
    budgets: tuple[int, ...] = (6, 12, 24)
    auc_weights: tuple[float, ...] = (0.25, 0.5, 0.25)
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

    def __post_init__(self) -> None:
        if self.ridge_alpha <= 0:
            raise EvalConfigError(f"ridge_alpha must be > 0, got {self.ridge_alpha}")
        if len(self.budgets) != len(self.auc_weights) or not np.isclose(sum(self.auc_weights), 1.0):
            raise EvalConfigError("need one AUC weight per budget, summing to 1")
        if list(self.budgets) != sorted(set(self.budgets)) or min(self.budgets) < 1:
            raise EvalConfigError(f"budgets must be increasing positive integers, got {list(self.budgets)}")
        if self.n_draws < 1 or self.window_stride < 1 or self.n_bootstrap < 1:
            raise EvalConfigError("n_draws, window_stride and n_bootstrap must be >= 1")
        if not 0.0 < self.confidence < 1.0:
            raise EvalConfigError(f"confidence must be in (0, 1), got {self.confidence}")
        if not self.families:
            raise EvalConfigError("families must not be empty")
        if len(set(self.exclude_quantities)) != len(self.exclude_quantities):
            raise EvalConfigError(f"exclude_quantities lists a name twice: {list(self.exclude_quantities)}")
        if self.probe_features not in PROBE_FEATURES:
            raise EvalConfigError(f"probe_features must be one of {', '.join(PROBE_FEATURES)}, "
                                  f"got {self.probe_features!r}")
        if self.fourier_features < 1:
            raise EvalConfigError(f"fourier_features must be >= 1, got {self.fourier_features}")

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
        """``to_dict`` without the Fourier settings when the probe is linear (they do nothing then)."""
        d = self.to_dict()
        if self.probe_features == "linear":
            for key in ("fourier_features", "fourier_seed"):
                d.pop(key)
        return d

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "EvalConfig":
        """Strict constructor: unknown keys are an ``EvalConfigError``."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise EvalConfigError(f"unknown eval config key(s): {', '.join(unknown)}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**values)

    def run_cache_key(self) -> dict[str, Any]:
        """The fields that change a run's per-episode scores (statistics settings excluded). A linear
        probe's key leaves the probe-feature fields out, so it equals the key before they existed
        (caches stay valid)."""
        d = self._effective_dict()
        for key in ("auc_weights", "n_bootstrap", "confidence", "stats_seed", "exclude_quantities"):
            d.pop(key)
        if self.probe_features == "linear":
            d.pop("probe_features")
        return d


def _setting(value: Any) -> str:
    """A config value as written on the command line (``--set``): lists comma-separated."""
    if isinstance(value, (list, tuple)):
        return ",".join(map(str, value)) if value else "none"
    return f"{value:g}" if isinstance(value, float) else str(value)


def preset(name: str) -> EvalConfig:
    """``paper`` (defaults) or ``smoke`` (12-episode smoke pool: budgets 2/4/8, 3 draws, stride 4)."""
    if name == "paper":
        return EvalConfig()
    if name == "smoke":
        return EvalConfig(budgets=(2, 4, 8), n_draws=3, window_stride=4, n_bootstrap=2000)
    raise EvalConfigError(f"unknown eval preset {name!r} (choose from paper, smoke)")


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
    """Episode endpoints of one run: ``acc/agr[family]`` are ``[E, F, K, D, Q]``."""

    tasks: dict[str, list[str]]
    acc: dict[str, np.ndarray]
    agr: dict[str, np.ndarray]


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
               maps: FeatureMaps | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Fit every (kind, budget, draw) probe on the (mapped) features; returns
    ``kind -> (weight [D_f, K*Dr*Q], bias [K*Dr*Q])``."""
    maps = maps or {}
    metas = source.episodes(cfg.label_split)
    position_of = {int(m.index): pos for pos, m in enumerate(metas)}
    stats: dict[str, list[list[RidgeStats]]] = {}
    for episode_index in union_of_draws(draws):
        pred = source.predict(cfg.label_split, position_of[episode_index])
        active = np.asarray(pred.active, dtype=bool)  # [W, N]
        labels = np.asarray(pred.labels, dtype=np.float64)  # [W, Q]
        for kind, feats in _features(pred, maps).items():
            ep = episode_stats(feats, active, labels)
            if kind not in stats:
                stats[kind] = [[RidgeStats.zeros(feats.shape[-1], labels.shape[-1]) for _ in draws]
                               for _ in cfg.budgets]
            for k, budget in enumerate(cfg.budgets):
                for d, draw in enumerate(draws):
                    if episode_index in draw.subsets[budget]:
                        stats[kind][k][d].add(ep)
        if progress:
            progress(f"label pool episode {episode_index}")
    probes = {}
    for kind, per_budget in stats.items():
        fitted = [fit_ridge(s, cfg.ridge_alpha) for row in per_budget for s in row]  # K*Dr, budget-major
        weight = np.concatenate([p.weight for p in fitted], axis=1)  # [D_f, K*Dr*Q]
        bias = np.concatenate([p.bias for p in fitted])  # [K*Dr*Q]
        probes[kind] = (weight, bias)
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
                weight, bias = probes[kind]
                decoded = feats.reshape(w * n, -1).astype(np.float64) @ weight + bias  # [W*N, K*Dr*Q]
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
    return RunScores(tasks=tasks, acc=acc, agr=agr)


def cache_key(checkpoint_sha256: str, manifest_sha256: str, cfg: EvalConfig) -> str:
    """sha256 over the run checkpoint, the dataset manifest and the score-relevant eval config."""
    blob = json.dumps({"format": CACHE_FORMAT, "checkpoint": checkpoint_sha256, "manifest": manifest_sha256,
                       "eval": cfg.run_cache_key()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def save_scores(path: Path, key: str, scores: RunScores) -> None:
    """Write ``scores`` to ``path`` (npz) atomically, tagged with its cache ``key``."""
    arrays: dict[str, np.ndarray] = {"key": np.array(key)}
    for family in scores.acc:
        arrays[f"acc/{family}"] = scores.acc[family]
        arrays[f"agr/{family}"] = scores.agr[family]
        arrays[f"tasks/{family}"] = np.array(scores.tasks[family])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def load_scores(path: Path, key: str, families: Sequence[str]) -> RunScores | None:
    """Cached scores at ``path`` if present, readable and made under the same ``key``; else None."""
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key:
                return None
            return RunScores(
                tasks={f: [str(t) for t in data[f"tasks/{f}"]] for f in families},
                acc={f: data[f"acc/{f}"] for f in families},
                agr={f: data[f"agr/{f}"] for f in families},
            )
    except (OSError, KeyError, ValueError):
        return None


REFERENCE_METHOD = "future-recon"  # delta = AUC_reference - AUC_candidate: positive favours CS-JEPA
CANDIDATE_METHOD = "cs-jepa"
METRICS = ("acc", "agr")


@dataclass
class ScoredRun:
    """One evaluated stage-1 run."""

    run_id: str
    method: str
    seed: int
    scores: RunScores


def run_summary(scores: RunScores, cfg: EvalConfig,
                kept: Sequence[int] | None = None) -> dict[str, dict[str, dict[str, dict[str, Any]]]]:
    """``kind -> metric -> family|'equal_weighted' -> {by_budget_draw, by_budget, auc, per_quantity_*}``.

    Episode values are task-balanced per family; ``by_budget`` averages the draws (and the ``kept``
    quantity indices, default all); ``auc`` applies the budget weights; ``equal_weighted`` is the
    mean of the families' values; ``per_quantity_*`` lists the kept quantities only.
    """
    from training.eval.endpoints import budget_auc, task_balanced_mean

    out: dict[str, dict[str, dict[str, dict[str, Any]]]] = {}
    for f_idx, kind in enumerate(FEATURE_KINDS):
        out[kind] = {}
        for metric in METRICS:
            arrays = getattr(scores, metric)
            per_family = {
                fam: task_balanced_mean(arrays[fam][:, f_idx], scores.tasks[fam]) for fam in cfg.families
            }  # fam -> [K, Dr, Q]
            if kept is not None:
                per_family = {fam: tb[..., list(kept)] for fam, tb in per_family.items()}  # [K, Dr, Q_kept]
            per_family["equal_weighted"] = np.mean([per_family[fam] for fam in cfg.families], axis=0)
            entry = {}
            for fam, tb in per_family.items():
                per_quantity = tb.mean(axis=1)  # [K, Q] draw-averaged
                by_budget = tb.mean(axis=2).mean(axis=1)  # [K]
                entry[fam] = {
                    "by_budget_draw": tb.mean(axis=2).tolist(),  # [K, Dr]
                    "by_budget": by_budget.tolist(),
                    "auc": float(budget_auc(by_budget, cfg.auc_weights)),
                    "per_quantity_by_budget": per_quantity.tolist(),
                    "per_quantity_auc": budget_auc(per_quantity, cfg.auc_weights).tolist(),  # [Q]
                }
            out[kind][metric] = entry
    return out


def pair_runs(runs: Sequence[ScoredRun]) -> list[tuple[int, ScoredRun, ScoredRun]]:
    """``(seed, reference run, candidate run)`` per seed; raises ``EvalConfigError`` if unpaired."""
    by_key: dict[tuple[str, int], ScoredRun] = {}
    for run in runs:
        if run.method not in (REFERENCE_METHOD, CANDIDATE_METHOD):
            raise EvalConfigError(f"run {run.run_id}: unknown method {run.method!r}")
        if (run.method, run.seed) in by_key:
            raise EvalConfigError(f"two {run.method} runs with seed {run.seed}: "
                                  f"{by_key[(run.method, run.seed)].run_id} and {run.run_id}")
        by_key[(run.method, run.seed)] = run
    seeds = sorted({seed for _, seed in by_key})
    for seed in seeds:
        for method in (REFERENCE_METHOD, CANDIDATE_METHOD):
            if (method, seed) not in by_key:
                other = by_key[(CANDIDATE_METHOD if method == REFERENCE_METHOD else REFERENCE_METHOD, seed)]
                raise EvalConfigError(f"run {other.run_id} (seed {seed}) has no {method} partner")
    return [(s, by_key[(REFERENCE_METHOD, s)], by_key[(CANDIDATE_METHOD, s)]) for s in seeds]


def summarise_runs(runs: Sequence[ScoredRun], cfg: EvalConfig,
                   quantity_names: Sequence[str] | None = None) -> dict[str, Any]:
    """Per-run summaries, paired effects, learning curves and relative AUC reductions.

    ``quantity_names`` (the scores' Q axis) is needed only when ``cfg.exclude_quantities`` is set;
    the result's ``quantity_names`` are the quantities it averaged over."""
    from training.eval.statistics import mean_ci, paired_effect

    pairs = pair_runs(runs)
    kept = None
    if cfg.exclude_quantities:
        if quantity_names is None:
            raise EvalConfigError("exclude_quantities needs the quantity names")
        kept = cfg.kept_quantities(quantity_names)
    summaries = {run.run_id: run_summary(run.scores, cfg, kept) for run in runs}
    stat_kw = dict(n_resamples=cfg.n_bootstrap, confidence=cfg.confidence, seed=cfg.stats_seed)
    groups = list(cfg.families) + ["equal_weighted"]
    effects: dict[str, Any] = {}
    curves: dict[str, Any] = {}
    reductions: dict[str, Any] = {}
    for kind in FEATURE_KINDS:
        effects[kind], curves[kind], reductions[kind] = {}, {}, {}
        for metric in METRICS:
            effects[kind][metric], reductions[kind][metric] = {}, {}
            curves[kind][metric] = {REFERENCE_METHOD: {}, CANDIDATE_METHOD: {}}
            for group in groups:
                def seed_values(field: str, column: int) -> list[np.ndarray]:
                    # column 1 = reference run, 2 = candidate run of each (seed, ref, cand) pair
                    return [np.asarray(summaries[p[column].run_id][kind][metric][group][field]) for p in pairs]

                ref_auc, cand_auc = np.array(seed_values("auc", 1)), np.array(seed_values("auc", 2))  # [S]
                ref_q = np.stack(seed_values("per_quantity_auc", 1))  # [S, Q]
                cand_q = np.stack(seed_values("per_quantity_auc", 2))
                effects[kind][metric][group] = {
                    "auc": paired_effect(ref_auc, cand_auc, **stat_kw).to_dict(),
                    "per_quantity_auc": [paired_effect(ref_q[:, q], cand_q[:, q], **stat_kw).to_dict()
                                         for q in range(ref_q.shape[1])],
                }
                ref_mean = float(ref_auc.mean())
                reductions[kind][metric][group] = (
                    100.0 * (ref_mean - float(cand_auc.mean())) / ref_mean if ref_mean > 0 else float("nan"))
                for column, method in ((1, REFERENCE_METHOD), (2, CANDIDATE_METHOD)):
                    by_budget = np.stack(seed_values("by_budget", column))  # [S, K]
                    curves[kind][metric][method][group] = [
                        dict(zip(("mean", "ci_low", "ci_high"), mean_ci(by_budget[:, k], **stat_kw)),
                             budget=int(budget))
                        for k, budget in enumerate(cfg.budgets)
                    ]
    names = None if quantity_names is None else [quantity_names[i] for i in (kept or range(len(quantity_names)))]
    return {
        **({"quantity_names": names} if names is not None else {}),
        "pairs": [{"seed": s, REFERENCE_METHOD: ref.run_id, CANDIDATE_METHOD: cand.run_id}
                  for s, ref, cand in pairs],
        "per_run": summaries,
        "effects": effects,
        "learning_curves": curves,
        "relative_auc_reduction_pct": reductions,
    }
