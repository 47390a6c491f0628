"""``swarm-eval``: label-efficiency evaluation of paired stage-1 runs.

    swarm-eval --data DIR --runs RUN [RUN ...] --out OUT [--preset paper|smoke] [--stride S]
               [--set KEY=VALUE ...] [--no-cache] [--no-progress]

Method and seed come from each ``RUN/config.json``; runs are paired by seed.  Writes
``OUT/results.json`` (everything), ``OUT/table.md`` (paper Table III layout) and three PNG figures;
per-run probe scores are cached in ``OUT/cache/<run>.npz`` keyed by the run's ``deploy.pt`` sha256,
the dataset manifest sha256 and the score-relevant eval config (a damaged cache file is noted and
recomputed).  Refusals (unknown or corrupt run, a run whose ``config.json`` and ``deploy.pt`` disagree
on method or seed, dataset mismatch or a dataset file that fails its manifest sha256, pair without a
shared stage-0 encoder, bad config value, ``--out`` not a folder) are one line and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
import typing
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from training.eval.cohort import ScoredRun, summarise_runs
from training.eval.pipeline import EvalConfig, EvalConfigError, make_draws, preset, score_run
from training.eval.score_cache import cache_key, load_scores, save_scores
from training.eval.budgets import union_of_draws
from training.eval.constant_probe import constant_probe_scores, constant_probe_summary
from training.eval.endpoints import label_variance_weights
from training.eval.reports import REPORT_FILES, write_reports
from training.eval.runs import check_runs, load_agent, read_run, training_deviations
from training.cli_common import OneLineParser, UsageError, run_cli

STAGING_DIR = ".staging"  # OUT/.staging: the new results.json and reports before they replace the old


def build_parser() -> argparse.ArgumentParser:
    """The ``swarm-eval`` argument parser."""
    p = OneLineParser(prog="swarm-eval", description="label-efficiency evaluation of paired stage-1 runs")
    p.add_argument("--data", required=True, help="dataset folder (swarm-data --out)")
    p.add_argument("--runs", required=True, nargs="+", help="stage-1 run folders of both methods")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--preset", choices=("paper", "smoke"), default="paper", help="eval preset (default paper)")
    p.add_argument("--stride", type=int, help="evaluate every S-th window (default: preset's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override an eval config field (repeatable; lists comma-separated)")
    p.add_argument("--no-cache", action="store_true", help="recompute every run even if cached")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    p.add_argument("--score-only", action="store_true",
                   help="score and cache the given runs (no pairing, no report): lets a cohort's runs be "
                        "scored as they finish; a later full call reads the cache")
    return p


def resolve_config(args: argparse.Namespace) -> EvalConfig:
    """Preset, then ``--stride``, then ``--set`` overrides (typed by the field's default)."""
    data = preset(args.preset).to_dict()
    if args.stride is not None:
        data["window_stride"] = args.stride
    overridden = set()
    for item in args.overrides:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or key not in data:
            raise EvalConfigError(f"--set expects KEY=VALUE with a known key, got {item!r} "
                                  f"(known: {', '.join(sorted(data))})")
        default = data[key]
        try:
            if isinstance(default, list):
                kind = _item_type(key)
                data[key] = [kind(part) for part in raw.split(",") if part.strip()]
            else:
                data[key] = type(default)(raw)
        except ValueError:
            raise EvalConfigError(f"--set {key}: cannot parse {raw!r}") from None
        overridden.add(key)
    if "budgets" in overridden and "auc_weights" not in overridden:
        # The preset's weights were derived from its own budgets: derive them again for the new ones.
        data["auc_weights"] = None
    return EvalConfig.from_dict(data)


def _item_type(key: str) -> type:
    """The element type of the tuple-valued ``EvalConfig`` field ``key`` (from its annotation, so an
    empty default, e.g. ``ridge_alpha_grid = ()``, still parses as numbers)."""
    hint = typing.get_type_hints(EvalConfig)[key]  # e.g. tuple[float, ...] or tuple[float, ...] | None
    for option in (typing.get_args(hint) if typing.get_origin(hint) is not tuple else (hint,)):
        if typing.get_origin(option) is tuple:
            return typing.get_args(option)[0]
    raise EvalConfigError(f"--set {key}: not a list field")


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


def _finite_or_null(value: Any) -> Any:
    """Replace NaN/inf (e.g. a reduction relative to a zero AUC) by None so the JSON is standard."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(v) for v in value]
    return value


def _label_spread(labels: LabelSource, families: Sequence[str], scales: np.ndarray,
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


def _check_out(out: Path) -> None:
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


def _make_out(out: Path) -> None:
    """Create ``OUT/cache`` (one-line ``UsageError`` if that is impossible) before any scoring."""
    try:
        (out / "cache").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"swarm-eval: error: cannot create {out / 'cache'}: {exc.strerror or exc}") from None


def run(argv: Sequence[str] | None) -> int:
    """Parse ``argv`` and evaluate (raises ``UsageError`` / ``EvalConfigError`` on user error)."""
    args = build_parser().parse_args(argv)
    cfg = resolve_config(args)
    from physics_server.collective import QUANTITY_NAMES, QUANTITY_SCALES
    from training.data import open_dataset

    kept = cfg.kept_quantities(QUANTITY_NAMES)  # an unknown excluded name refuses before any work

    try:
        dataset = open_dataset(args.data)
    except Exception as exc:  # the reader raises one-line errors for a missing or malformed dataset
        line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise UsageError(f"swarm-eval: error: cannot open dataset {args.data}: {line}") from None
    out = Path(args.out)
    _check_out(out)  # before any work: a file in the way would otherwise fail after all the scoring
    manifest_sha = dataset.manifest_sha256
    records = [read_run(Path(p)) for p in args.runs]
    check_runs(records, manifest_sha, paired=not args.score_only)
    try:  # scores and the label statistics read these files: an edited one must not pass as this dataset
        dataset.verify()
    except Exception as exc:
        line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise UsageError(f"swarm-eval: error: dataset {args.data} does not match its manifest: {line}") from None
    scales = np.asarray(QUANTITY_SCALES, dtype=np.float64)  # [10]
    say = (lambda msg: None) if args.no_progress else (lambda msg: print(f"[swarm-eval] {msg}", file=sys.stderr))
    missing = [name for name in (cfg.label_split, *cfg.families) if name not in dataset.splits]
    if missing:
        raise UsageError(f"swarm-eval: error: dataset {args.data} has no split(s) {', '.join(missing)}")
    labels = LabelSource(dataset, cfg.window_stride, records[0].max_horizon)  # draws, label variance, constant
    try:  # the draws depend on the dataset only: refuse impossible budgets before any compute
        draws = make_draws(labels, cfg)
    except ValueError as exc:
        raise UsageError(f"swarm-eval: error: {exc}") from None
    spread = None if args.score_only else _label_spread(labels, cfg.families, scales, kept)
    weights = None
    if cfg.quantity_scaling == "label_variance" and spread is not None:  # refuses a flat quantity before any compute
        try:
            weights = label_variance_weights(np.asarray(spread["equal_weighted"]), scales[kept],
                                             [QUANTITY_NAMES[i] for i in kept])
        except ValueError as exc:
            raise UsageError(f"swarm-eval: error: {exc}") from None
    keys = {rec.run_id: cache_key(rec.deploy_sha256, manifest_sha, cfg, scales) for rec in records}
    _make_out(out)
    for rec in records:
        entry = out / "cache" / f"{rec.run_id}.npz"
        if entry.exists() and not entry.is_file():  # the cache write would fail after the scoring
            raise UsageError(f"swarm-eval: error: {entry} exists and is not a file")
    note = lambda msg: print(f"[swarm-eval] note: {msg}", file=sys.stderr)  # noqa: E731 (shown even with --no-progress)
    cached_scores = {} if args.no_cache else {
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
                      disable=args.no_progress) as bar:
                try:
                    scores = score_run(source, cfg, scales, progress=lambda _msg: bar.update(1))
                except (EvalConfigError, ValueError) as exc:
                    raise UsageError(f"swarm-eval: error: run {rec.run_id}: {exc}") from None
            save_scores(cache_path, key, scores)
        say(f"run {i + 1}/{len(records)} {rec.run_id}: {'cached' if cached else 'scored'} "
            f"in {time.perf_counter() - start:.1f} s")
        if args.score_only:
            continue
        scored.append(ScoredRun(rec.run_id, rec.method, rec.seed, scores))
        run_meta[rec.run_id] = {"method": rec.method, "seed": rec.seed, "path": str(rec.path.resolve()),
                                "deploy_sha256": rec.deploy_sha256, "stage0_sha256": rec.stage0_sha256,
                                "cache_key": key, "from_cache": cached}
    if args.score_only:
        say(f"scored {len(records)} run(s) into {out / 'cache'}; no report (--score-only)")
        return 0
    start = time.perf_counter()  # the floor of every probe: the labels only, no model (seconds)
    constant = constant_probe_summary(
        constant_probe_scores(labels, cfg, scales),
        cfg, kept if cfg.exclude_quantities else None, weights)
    say(f"constant probe scored in {time.perf_counter() - start:.1f} s")
    results = {
        "config": cfg.to_dict(),
        "protocol_deviations": cfg.protocol_deviations() + training_deviations(records),
        "dataset": str(Path(args.data).resolve()),
        "dataset_manifest_sha256": manifest_sha,
        "quantity_scales": scales[kept].tolist(),
        "label_variance_in_scale_units": spread,
        "draws": [{"draw": d.draw, "subsets": {str(k): list(v) for k, v in d.subsets.items()}} for d in draws],
        "runs": run_meta,
        **summarise_runs(scored, cfg, QUANTITY_NAMES, weights),
        "constant_probe": {"acc": constant},
        **({"selected_ridge_alpha": {run.run_id: {kind: a.tolist() for kind, a in run.scores.alphas.items()}
                                     for run in scored}} if cfg.ridge_alpha_grid else {}),
    }
    written = _publish(results, out)
    say(f"wrote {out / 'results.json'} and {', '.join(p.name for p in written[1:])}")
    return 0


def _publish(results: dict, out: Path) -> list[Path]:
    """Write results.json and the reports into ``OUT/.staging`` and only then rename each into
    ``OUT`` (results.json last), so a failed write (a full disk) leaves the previous evaluation's
    files as they were instead of a new results.json next to old reports."""
    staging = out / STAGING_DIR
    shutil.rmtree(staging, ignore_errors=True)  # a killed earlier run's leftovers
    staging.mkdir(parents=True)
    try:
        (staging / "results.json").write_text(json.dumps(_finite_or_null(results), indent=1, allow_nan=False))
        reports = write_reports(results, staging)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    for path in [*reports, staging / "results.json"]:
        os.replace(path, out / path.name)
    staging.rmdir()
    return [out / "results.json", *(out / p.name for p in reports)]


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: ``swarm-eval`` (returns the exit code)."""
    return run_cli("swarm-eval", run, argv, user_errors=(EvalConfigError,),
                   interrupted="rerun the same command; finished runs are cached")


if __name__ == "__main__":
    sys.exit(main())
