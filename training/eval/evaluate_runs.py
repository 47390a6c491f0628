"""Evaluate a cohort of stage-1 runs end to end (what ``swarm-eval`` does once its flags are parsed).

Checks every input before any compute (dataset, runs, budgets, the ``--out`` folder), scores each
run or reads its cached scores (``OUT/cache/<run>.npz``, keyed by the run's ``deploy.pt`` sha256,
the dataset manifest sha256 and the score-relevant eval config), scores the constant probe, and
computes (or reads, ``OUT/oracle/``) the oracle rows (``training.eval.eval_oracle``), reweights every
accuracy score into the three quantity views (``training.eval.quantity_views``) and publishes
``results.json`` and the reports through ``OUT/.staging``. A refusal is a one-line
``UsageError`` (exit code 2), like those of ``training.eval.runs``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from tqdm import tqdm

from swarm_common.cli import UsageError
from swarm_common.one_line import first_line
from training.eval.budgets import union_of_draws
from training.eval.cohort import ScoredRun, summarise_runs, summarise_views
from training.eval.constant_probe import constant_probe_scores, constant_probe_summary
from training.eval.eval_oracle import ORACLE_DIR, checked_oracle_config, oracle_report, oracle_view_scores
from training.eval.pipeline import EvalConfig, EvalConfigError, RunScores, make_draws, score_run
from training.eval.quantity_views import VIEWS, label_variance_weights, view_weights
from training.eval.reports import REPORT_FILES, write_reports
from training.eval.runs import check_runs, load_agent, read_run, training_deviations
from training.eval.scales import fixed_scales
from training.eval.score_cache import cache_key, load_scores, save_scores

log = logging.getLogger(__name__)
STAGING_DIR = ".staging"  # OUT/.staging: the new results.json and reports before they replace the old


@dataclass(frozen=True)
class EvalRequest:
    """One evaluation: the dataset and run folders, the output folder and the resolved config."""

    data: str
    runs: Sequence[str]
    out: Path
    cfg: EvalConfig
    use_cache: bool = True
    score_only: bool = False  # score and cache the runs; no pairing, no report
    progress: bool = True  # progress lines and bars on stderr
    preset: str | None = None  # the --preset the config started from (results.json's eval_preset)
    oracle: bool = True  # compute (or reuse) the oracle rows beside the methods (--no-oracle: not)


@dataclass
class EvalOutcome:
    """What ``evaluate_runs`` wrote: the published files (results.json first), none for ``score_only``."""

    written: list[Path]
    runs_scored: int
    results: dict | None = None  # what results.json holds (None for ``score_only``)


class LabelSource:
    """``PredictionSource`` of an opened dataset without a model: every scored window's labels and
    active robots, no features (``training.predict.label_windows``); what the constant probe and
    the label-variance column read. Each episode is read once and its windows kept (labels and
    active flags only, a few MB for the paper dataset), so the two share one pass over the files."""

    def __init__(self, dataset: Any, stride: int, max_horizon: int = 4):
        self.dataset, self.stride, self.max_horizon = dataset, stride, max_horizon
        self._splits: dict[str, Any] = {}
        self._windows: dict[tuple[str, int], Any] = {}  # (split, position) -> WindowPredictions

    def _split(self, name: str) -> Any:
        if name not in self._splits:
            if name not in self.dataset.splits:
                raise UsageError(f"swarm-eval: error: dataset has no split {name!r}")
            self._splits[name] = self.dataset.split(name)
        return self._splits[name]

    def episodes(self, split: str) -> Sequence[Any]:
        return self._split(split).episodes

    def predict(self, split: str, position: int) -> Any:
        from training.predict import label_windows

        key = (split, int(position))
        if key not in self._windows:
            self._windows[key] = label_windows(self._split(split).load(position), self.stride, self.max_horizon)
        return self._windows[key]


class DatasetSource(LabelSource):
    """``PredictionSource`` of one agent over an opened dataset (episodes loaded one at a time)."""

    def __init__(self, dataset: Any, agent: Any, stride: int):
        super().__init__(dataset, stride)
        self.agent = agent

    def predict(self, split: str, position: int) -> Any:
        from training.predict import predict_episode

        return predict_episode(self.agent, self._split(split).load(position), stride=self.stride)


def label_spread(labels: LabelSource, families: Sequence[str], scales: np.ndarray,
                 kept: Sequence[int]) -> dict[str, list]:
    """Per evaluation family (and their mean, ``equal_weighted``): the variance of every kept
    quantity's labels in units of its scale (how much it can weigh in E_acc), over exactly the
    labels that are scored (``labels``' windows with an active robot, which are the ones
    ``episode_endpoints`` keeps), not every frame of the episodes."""
    from training.eval.endpoints import scaled_label_variance

    spread = {}
    for family in families:
        parts = []
        for i in range(len(labels.episodes(family))):
            windows = labels.predict(family, i)
            parts.append(windows.labels[windows.active.any(axis=1)])  # [W_valid, 10]
        spread[family] = scaled_label_variance(np.concatenate(parts), scales)[list(kept)]
    spread["equal_weighted"] = np.mean([spread[f] for f in families], axis=0)
    return {k: v.tolist() for k, v in spread.items()}


def evaluate_runs(request: EvalRequest) -> EvalOutcome:
    """Check, score (or read from the cache) and report ``request.runs``; see the module docstring."""
    from physics_server.collective import QUANTITY_NAMES
    from training.data import open_dataset

    cfg, out = request.cfg, request.out
    kept = cfg.kept_quantities(QUANTITY_NAMES)  # an unknown excluded name refuses before any work
    try:
        dataset = open_dataset(request.data)
    except Exception as exc:  # the reader raises one-line errors for a missing or malformed dataset
        raise UsageError(f"swarm-eval: error: cannot open dataset {request.data}: {first_line(exc)}") from None
    check_out(out)  # before any work: a file in the way would otherwise fail after all the scoring
    manifest_sha = dataset.manifest_sha256
    records = [read_run(Path(p)) for p in request.runs]
    check_runs(records, manifest_sha, paired=not request.score_only)
    try:  # scores and the label statistics read these files: an edited one must not pass as this dataset
        dataset.verify()
    except Exception as exc:
        raise UsageError(f"swarm-eval: error: dataset {request.data} does not match its manifest: "
                         f"{first_line(exc)}") from None
    scales = fixed_scales(dataset.manifest.get("config") or {})  # [10]
    say = progress_lines(request.progress)
    missing = [name for name in (cfg.label_split, *cfg.families) if name not in dataset.splits]
    if missing:
        raise UsageError(f"swarm-eval: error: dataset {request.data} has no split(s) {', '.join(missing)}")
    labels = LabelSource(dataset, cfg.window_stride, records[0].max_horizon)  # draws, label variance, constant
    try:  # the draws depend on the dataset only: refuse impossible budgets before any compute
        draws = make_draws(labels, cfg)
    except ValueError as exc:
        hint = preset_hint(dataset.manifest.get("config"), cfg) if "exceeds the label pool" in str(exc) else ""
        raise UsageError(f"swarm-eval: error: {exc}{hint}") from None
    spread = None if request.score_only else label_spread(labels, cfg.families, scales, kept)
    weights = None
    if cfg.quantity_scaling == "label_variance" and spread is not None:  # refuses a flat quantity before any compute
        try:
            weights = label_variance_weights(np.asarray(spread["equal_weighted"]), scales[kept],
                                             [QUANTITY_NAMES[i] for i in kept])
        except ValueError as exc:
            raise UsageError(f"swarm-eval: error: {exc}") from None
    keys = {rec.run_id: cache_key(rec.deploy_sha256, manifest_sha, cfg, scales) for rec in records}
    make_out(out)
    for rec in records:
        entry = out / "cache" / f"{rec.run_id}.npz"
        if entry.exists() and not entry.is_file():  # the cache write would fail after the scoring
            raise UsageError(f"swarm-eval: error: {entry} exists and is not a file")
    note = log.warning  # shown even with --no-progress (not with -q)
    cached_scores = {} if not request.use_cache else {
        rec.run_id: load_scores(out / "cache" / f"{rec.run_id}.npz", keys[rec.run_id], cfg.families,
                                on_damaged=note)
        for rec in records}
    # Load every checkpoint that must be scored before any compute: a bad file refuses at once.
    agents = {rec.run_id: load_agent(rec) for rec in records if cached_scores.get(rec.run_id) is None}
    scored, run_meta = [], {}
    for i, rec in enumerate(records):
        key, cache_path = keys[rec.run_id], out / "cache" / f"{rec.run_id}.npz"
        scores = cached_scores.get(rec.run_id)
        cached = scores is not None
        start = time.perf_counter()
        if scores is None:
            say(f"run {i + 1}/{len(records)} {rec.run_id} ({rec.method}, seed {rec.seed}): predicting and probing")
            source = DatasetSource(dataset, agents.pop(rec.run_id), cfg.window_stride)
            n_episodes = len(union_of_draws(draws)) + sum(len(source.episodes(f)) for f in cfg.families)
            with tqdm(total=n_episodes, desc=rec.run_id, unit="episode", file=sys.stderr, leave=False,
                      disable=not request.progress) as bar:
                try:
                    scores = score_run(source, cfg, scales, progress=lambda _msg: bar.update(1))
                except (EvalConfigError, ValueError) as exc:
                    raise UsageError(f"swarm-eval: error: run {rec.run_id}: {exc}") from None
            save_scores(cache_path, key, scores)
        say(f"run {i + 1}/{len(records)} {rec.run_id}: {'cached' if cached else 'scored'} "
            f"in {time.perf_counter() - start:.1f} s")
        if request.score_only:
            continue
        scored.append(ScoredRun(rec.run_id, rec.method, rec.seed, scores))
        run_meta[rec.run_id] = {"method": rec.method, "seed": rec.seed, "path": str(rec.path.resolve()),
                                "deploy_sha256": rec.deploy_sha256, "stage0_sha256": rec.stage0_sha256,
                                "cache_key": key, "from_cache": cached}
    if request.score_only:
        return EvalOutcome([], len(records))
    start = time.perf_counter()  # the floor of every probe: the labels only, no model (seconds)
    constant_scores = constant_probe_scores(labels, cfg, scales)
    constant = constant_probe_summary(constant_scores, cfg, kept if cfg.exclude_quantities else None, weights)
    say(f"constant probe scored in {time.perf_counter() - start:.1f} s")
    oracle, oracle_rows = oracle_section(request, manifest_sha, records, kept, say)
    results = {
        "config": cfg.to_dict(),
        **({"eval_preset": request.preset} if request.preset else {}),
        "protocol_deviations": cfg.protocol_deviations() + training_deviations(records),
        "dataset": str(Path(request.data).resolve()),
        "dataset_manifest_sha256": manifest_sha,
        "quantity_scales": scales[kept].tolist(),
        "label_variance_in_scale_units": spread,
        "draws": [{"draw": d.draw, "subsets": {str(k): list(v) for k, v in d.subsets.items()}} for d in draws],
        "runs": run_meta,
        **summarise_runs(scored, cfg, QUANTITY_NAMES, weights),
        "constant_probe": {"acc": constant},
        "quantity_views": quantity_view_results(scored, cfg, scales, kept, spread, constant_scores, oracle_rows),
        "oracle": oracle,
        **({"selected_ridge_alpha": {run.run_id: {kind: a.tolist() for kind, a in run.scores.alphas.items()}
                                     for run in scored}} if cfg.ridge_alpha_grid else {}),
    }
    return EvalOutcome(publish(results, out), len(records), results)


def oracle_section(request: EvalRequest, manifest_sha: str, records: Sequence[Any], kept: Sequence[int],
                   say: Callable[[str], None]) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """``(results["oracle"], report)``: where the oracle rows come from and why any are missing, and
    the oracle report (None with ``--no-oracle`` or when the oracle cannot run)."""
    if not request.oracle:
        return {"skipped": "--no-oracle", "notes": []}, None
    note = checked_oracle_config(request.cfg)
    if note:
        log.warning("%s", note)
        return {"skipped": note, "notes": [note]}, None
    start = time.perf_counter()
    try:
        report, cached, notes = oracle_report(request.data, request.out, request.cfg, manifest_sha, records,
                                              request.progress, say)
    except UsageError as exc:  # e.g. an unreadable stage-0 file: the methods' evaluation still stands
        note = f"no oracle rows: {first_line(exc).removeprefix('swarm-eval: error: ')}"
        log.warning("%s", note)
        return {"skipped": note, "notes": [note]}, None
    say(f"oracle rows {'read' if cached else 'computed'} in {time.perf_counter() - start:.1f} s")
    return {"folder": ORACLE_DIR, "from_cache": cached, "rows": [r for r in report["rows"] if r != "constant"],
            "stage0": report["stage0"], "notes": notes, "seconds": report.get("seconds")}, report


def quantity_view_results(scored: Sequence[ScoredRun], cfg: EvalConfig, scales: np.ndarray, kept: Sequence[int],
                          spread: dict[str, list], constant: RunScores,
                          oracle: dict[str, Any] | None) -> dict[str, Any]:
    """``results["quantity_views"]``: per view (``VIEWS``), the kept quantities' accuracy weights, every
    run's AUCs, the methods' seed means, the paired effects, the constant probe's and the oracle
    rows' AUCs, all from the fixed-scale scores already computed."""
    from physics_server.collective import QUANTITY_NAMES

    names = [QUANTITY_NAMES[i] for i in kept]
    variance = np.asarray(spread["equal_weighted"])  # [Q_kept]
    views = {view: view_weights(view, scales[kept], variance, names) for view in VIEWS}
    out = summarise_views(scored, cfg, views, QUANTITY_NAMES)
    oracle_scores = None if oracle is None else oracle_view_scores(oracle, cfg, kept, views)
    for view, weights in views.items():
        floor = constant_probe_summary(constant, cfg, kept if cfg.exclude_quantities else None, weights)
        out[view]["constant"] = {group: entry["auc"] for group, entry in floor.items()}
        out[view]["oracle"] = {} if oracle_scores is None else oracle_scores[view]
    flat = [n for n, w in zip(names, views["label_variance"]["acc"]) if w == 0.0]
    return {"primary": cfg.quantity_scaling, "quantity_names": names, "flat_quantities": flat, "views": out}


def preset_hint(data_config: Any, cfg: EvalConfig) -> str:
    """The hint after "label budget K exceeds the label pool": `` (a smoke dataset: pass --preset
    smoke, ...)`` when the dataset is a data preset's whose eval budgets are not ``cfg``'s (the
    paper's budgets exceed a smoke train split), else how to lower the budgets."""
    from training.data.config import preset_of
    from training.eval.pipeline import preset

    name = preset_of(data_config) if isinstance(data_config, dict) else None
    if name is not None and preset(name).budgets != cfg.budgets:
        budgets = ",".join(map(str, preset(name).budgets))
        return f" (a {name} dataset: pass --preset {name}, whose label budgets are {budgets})"
    return " (lower the budgets with --set budgets=K1,K2,K3, or use a dataset with a larger label split)"


def progress_lines(enabled: bool) -> Callable[[str], None]:
    """``say(message)``: one ``[swarm-eval]`` progress line on stderr (logged at INFO), or nothing."""
    if not enabled:
        return lambda message: None
    return log.info


def check_out(out: Path) -> None:
    """Refuse an ``--out`` (or its ``cache`` folder) that exists and is not a folder, or sits under a
    file, before any work is done."""
    for path in (out, out / "cache", out / STAGING_DIR):
        if path.exists() and not path.is_dir():
            raise UsageError(f"swarm-eval: error: --out {out}: {path} exists and is not a folder")
    for name in ("results.json", *REPORT_FILES):  # they are written after the scoring
        if (out / name).exists() and not (out / name).is_file():
            raise UsageError(f"swarm-eval: error: --out {out}: {out / name} exists and is not a file")
    for parent in out.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"swarm-eval: error: --out {out}: {parent} is not a folder")
            break


def make_out(out: Path) -> None:
    """Create ``OUT/cache`` (one-line ``UsageError`` if that is impossible) before any scoring."""
    try:
        (out / "cache").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"swarm-eval: error: cannot create {out / 'cache'}: {exc.strerror or exc}") from None


def finite_or_null(value: Any) -> Any:
    """Replace NaN/inf (e.g. a reduction relative to a zero AUC) by None so the JSON is standard."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_null(v) for v in value]
    return value


def publish(results: dict, out: Path) -> list[Path]:
    """Write results.json and the reports into ``OUT/.staging`` and only then rename each into
    ``OUT`` (results.json last), so a failed write (a full disk) leaves the previous evaluation's
    files as they were instead of a new results.json next to old reports."""
    staging = out / STAGING_DIR
    shutil.rmtree(staging, ignore_errors=True)  # a killed earlier run's leftovers
    staging.mkdir(parents=True)
    try:
        (staging / "results.json").write_text(json.dumps(finite_or_null(results), indent=1, allow_nan=False))
        reports = write_reports(results, staging)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    for path in [*reports, staging / "results.json"]:
        os.replace(path, out / path.name)
    staging.rmdir()
    return [out / "results.json", *(out / p.name for p in reports)]


__all__ = ["EvalOutcome", "EvalRequest", "evaluate_runs", "preset_hint", "LabelSource", "DatasetSource",
           "label_spread", "progress_lines", "check_out", "make_out", "publish", "STAGING_DIR"]
