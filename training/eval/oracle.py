"""``swarm-eval oracle``: what a dataset allows a probe, before any method is trained.

A method's probe reads a prediction of the future; the oracle gives the same probes the truth
(``training.eval.oracle_data``: R_{t+4}, Z_{t+4} with a stage-0 target encoder, y(t)) through the
evaluation pipeline itself, next to the constant probe, persistence (yhat = y(t)) and label
statistics (``training.eval.oracle_stats``). If the paper's probe cannot beat a constant on the
true targets, no method can beat it on predicted ones, whatever it learned.

Rows (``ROWS``): ``constant``; ``persistence_t2`` / ``persistence_t4`` (y(t) scored against
y(t+2) / y(t+4)); ``paper_{R,Z,y_t}`` (the eval config's probe, the paper's alpha 1e-3);
``cv_{R,Z}`` (alpha per quantity by episode-grouped cross-validation over ``ridge_alpha_grid``).
Criteria per family, on fixed scales:

* C1: ``cv_R`` and ``cv_Z``: constant AUC / probe AUC >= ``c1_ratio`` and the probe's AUC below the
  constant's on >= ``c1_min_quantities`` quantities;
* C1b: ``paper_R`` no worse than the constant at ``c1b_budgets`` (``paper_Z`` reported, no criterion);
* C2: within-episode share of label variance >= ``c2_within_share`` for >= ``c2_min_quantities``;
* C3: persistence AUC at t+4 / constant AUC >= ``c3_persistence_share`` (t+2 reported).

``run_oracle(data, out, cfg, stage0=...)`` computes and writes ``oracle.json``, ``oracle.md``,
``oracle.png`` and ``oracle_config.json``; ``compute_oracle`` returns the report dict only.
"""

from __future__ import annotations

import functools
import logging
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from swarm_common.cli import UsageError
from swarm_common.one_line import first_line
from training.eval.budgets import union_of_draws
from training.eval.cohort import run_summary
from training.eval.constant_probe import constant_probe_scores
from training.eval.oracle_config import ROWS, STAGE0_ROWS, OracleConfig
from training.eval.oracle_data import OracleFeatureSource, OracleTable, load_target_encoder, oracle_windows
from training.eval.oracle_report import write_oracle
from training.eval.oracle_stats import (VIEWS, criteria, label_statistics, persistence_errors, reduce_errors,
                                        scaled_variance, view_weights)
from training.eval.pipeline import SELECTION_SPLIT, make_draws, score_run
from training.eval.scales import fixed_scales

log = logging.getLogger(__name__)
PROG = "swarm-eval oracle"
EQUAL_WEIGHTED = "equal_weighted"  # mean over the scored test families (not the selection split)


def _refuse(message: str) -> UsageError:
    return UsageError(f"swarm-eval: error: {message}")


def open_checked_dataset(data: str | Path) -> Any:
    """The dataset at ``data``, verified against its manifest (a one-line ``UsageError`` otherwise)."""
    from training.data import open_dataset

    try:
        dataset = open_dataset(data)
        dataset.verify()
    except Exception as exc:  # the reader raises one-line errors for a missing, malformed or edited dataset
        raise _refuse(f"cannot use dataset {data}: {first_line(exc)}") from None
    return dataset


def checked_rows(rows: Sequence[str] | None, stage0: str | Path | None) -> tuple[str, ...]:
    """The rows to compute, in ``ROWS`` order; Z rows need a stage-0 checkpoint."""
    if rows is None:
        return tuple(r for r in ROWS if stage0 is not None or r not in STAGE0_ROWS)
    unknown = sorted(set(rows) - set(ROWS))
    if unknown:
        raise _refuse(f"unknown oracle row(s) {', '.join(unknown)} (known: {', '.join(ROWS)})")
    if stage0 is None and set(rows) & set(STAGE0_ROWS):
        raise _refuse(f"rows {', '.join(sorted(set(rows) & set(STAGE0_ROWS)))} need --stage0")
    return tuple(r for r in ROWS if r in rows or r == "constant")  # every criterion reads the constant


def compute_oracle(data: str | Path, cfg: OracleConfig | None = None, stage0: str | Path | None = None,
                   rows: Sequence[str] | None = None, progress: bool = False) -> dict[str, Any]:
    """The oracle report of the dataset folder ``data`` (module docstring); refusals are one-line
    ``UsageError`` s."""
    from physics_server.collective import QUANTITY_NAMES
    from training.checkpointing import file_sha256

    cfg = cfg or OracleConfig()
    rows = checked_rows(rows, stage0)
    dataset = open_checked_dataset(data)
    missing = [f for f in (cfg.eval.label_split, *cfg.families) if f not in dataset.splits]
    if missing:
        raise _refuse(f"unknown family {', '.join(missing)}: dataset {data} has splits {', '.join(dataset.splits)}")
    encoder = None
    if stage0 is not None:
        from agents.checkpoint import CheckpointError

        try:
            encoder = load_target_encoder(stage0)
        except (CheckpointError, OSError) as exc:
            raise _refuse(f"--stage0 {stage0}: {first_line(exc)}") from None
    scales = fixed_scales(dataset.manifest.get("config") or {})  # [Q]
    table = OracleTable(dataset, functools.partial(
        oracle_windows, stride=cfg.eval.window_stride, scales=scales, change_tolerance=cfg.change_tolerance,
        short_horizon=cfg.short_horizon, target_encoder=encoder))
    paper_cfg, cv_cfg = cfg.probe_config(False), cfg.probe_config(True)
    try:  # the draws read metadata only: an impossible budget refuses before any compute
        draws = make_draws(table, paper_cfg)
    except ValueError as exc:
        raise _refuse(str(exc)) from None
    started = time.perf_counter()
    pool = {int(m.index): p for p, m in enumerate(table.episodes(paper_cfg.label_split))}
    needed = [(paper_cfg.label_split, pool[i]) for i in union_of_draws(draws)] + [
        (f, p) for f in cfg.families for p in range(len(table.episodes(f)))]
    for split, position in tqdm(needed, desc="oracle: true targets", disable=not progress, leave=False):
        table.windows(split, position)
    timings = {"true_targets": time.perf_counter() - started}

    errors: dict[str, dict[str, np.ndarray]] = {}  # row -> family -> [K, Q] fixed-scale terms
    alphas: dict[str, list] = {}
    for row in rows:
        started = time.perf_counter()
        errors[row], chosen = row_errors(row, table, paper_cfg, cv_cfg, scales, progress)
        if chosen is not None:
            alphas[row] = chosen
        timings[row] = time.perf_counter() - started
        log.info("oracle row %s: %.1f s", row, timings[row])
    statistics = {f: label_statistics(table, f, cfg.eigen_floor) for f in cfg.families}
    variance = {f: scaled_variance(table, f, scales) for f in cfg.families}
    weights = view_weights(scales, np.mean([variance[f] for f in cfg.families], axis=0))
    tests = [f for f in cfg.families if f != SELECTION_SPLIT]
    groups = list(cfg.families) + ([EQUAL_WEIGHTED] if tests else [])
    for row in rows:
        if tests:
            errors[row][EQUAL_WEIGHTED] = np.mean([errors[row][f] for f in tests], axis=0)
    scores = {row: {g: {view: reduce_errors(errors[row][g], weights[view], _auc_weights(row, paper_cfg))
                         for view in VIEWS} for g in groups} for row in rows}
    budgets = list(paper_cfg.budgets)
    judged = {g: criteria(cfg, {row: scores[row][g]["fixed"] for row in rows}, statistics.get(g), budgets)
              for g in groups}
    return {
        "format": "oracle", "format_version": 1,
        "dataset": {"path": str(data), "manifest_sha256": dataset.manifest_sha256},
        "stage0": None if stage0 is None else {"path": str(stage0),
                                               "sha256": file_sha256(stage0)},
        "config": {**cfg.to_dict(), "eval": paper_cfg.to_dict()},
        "quantity_names": list(QUANTITY_NAMES), "fixed_scales": scales.tolist(),
        "budgets": budgets, "families": list(cfg.families), "groups": groups, "rows": list(rows),
        "views": {"names": list(VIEWS), "weights": {v: w.tolist() for v, w in weights.items()}},
        "per_quantity_errors_fixed": {row: {g: e.tolist() for g, e in errors[row].items()} for row in rows},
        "scores": scores,  # row -> group -> view -> {by_budget, auc, per_quantity_auc}
        "cv_alphas": alphas,
        "label_statistics": statistics,
        "label_variance_scaled": {f: v.tolist() for f, v in variance.items()},
        "criteria": judged,
        "seconds": timings,
    }


def _auc_weights(row: str, cfg: Any) -> tuple[float, ...]:
    """Persistence has no label budget: its one value is its AUC."""
    return (1.0,) if row.startswith("persistence") else tuple(cfg.auc_weights)


def row_errors(row: str, table: OracleTable, paper_cfg: Any, cv_cfg: Any, scales: np.ndarray,
                progress: bool) -> tuple[dict[str, np.ndarray], list | None]:
    """``family -> [K, Q]`` fixed-scale accuracy terms of one row, and the CV alphas ``[K, Dr, Q]``."""
    if row.startswith("persistence"):
        short = row == "persistence_t2"
        return {f: persistence_errors(table, f, scales, short) for f in paper_cfg.families}, None
    if row == "constant":
        scores = constant_probe_scores(OracleFeatureSource(table, "R"), paper_cfg, scales)
        cfg = paper_cfg
    else:
        kind, target = row.split("_", 1)
        cfg = cv_cfg if kind == "cv" else paper_cfg
        n_steps = len(union_of_draws(make_draws(table, cfg))) + sum(len(table.episodes(f)) for f in cfg.families)
        with tqdm(total=n_steps, desc=f"oracle: {row}", disable=not progress, leave=False) as bar:
            scores = score_run(OracleFeatureSource(table, target), cfg, scales, progress=lambda _: bar.update(1))
    summary = run_summary(scores, cfg)["z"]["acc"]  # the oracle feature sits in the z slot
    errors = {f: np.asarray(summary[f]["per_quantity_by_budget"]) for f in cfg.families}  # [K, Q]
    chosen = None if not scores.alphas else np.asarray(scores.alphas["z"]).tolist()
    return errors, chosen


def run_oracle(data: str | Path, out: str | Path, cfg: OracleConfig | None = None, stage0: str | Path | None = None,
               rows: Sequence[str] | None = None, progress: bool = False) -> dict[str, Any]:
    """``compute_oracle``, then write its files into ``out`` (made if missing); returns the report."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise _refuse(f"--out {out} exists and is not a folder")
    report = compute_oracle(data, cfg, stage0, rows, progress)
    write_oracle(report, out)
    return report
