"""The oracle rows of an evaluation: what the evaluated dataset allows a probe (``training.eval.oracle``),
scored beside the methods in every quantity view.

``swarm-eval`` computes, through ``run_oracle``, the rows ``EVAL_ROWS`` on its own families, budgets,
draws and stride (the paper's fixed-alpha probe; the slow cross-validated rows are left out) into
``OUT/oracle/`` and reuses that ``oracle.json`` while the dataset's manifest sha256, the oracle
config, the rows and the stage-0 checkpoint are the same. The true-latent row needs the stage-0
checkpoint the runs were trained from: each run's ``config.json`` records its path (``stage0``) and
sha256; the file is looked for there, relative to the run folder's ancestors and as
``<run folder>/../../stage0/stage0.pt`` (the layout of ``swarm-experiment``), and used only if its
sha256 matches. Without it the Z row is skipped with a note.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from training.eval.pipeline import EvalConfig, EvalConfigError

log = logging.getLogger(__name__)
EVAL_ROWS = ("persistence_t4", "paper_R", "paper_Z", "paper_y_t")  # beside the constant probe
ORACLE_DIR = "oracle"  # OUT/oracle/: oracle.json, oracle.md, oracle.png, oracle_config.json


def oracle_config(cfg: EvalConfig) -> Any:
    """The ``OracleConfig`` of an evaluation: its families and probe settings, the fixed alpha (an
    alpha grid is the methods' sensitivity analysis, not the oracle's paper rows)."""
    from training.eval.oracle_config import OracleConfig

    folds = max(2, min(cfg.cv_folds, min(cfg.budgets)))  # validated by the config, the CV rows are not run
    probe = dataclasses.replace(cfg, ridge_alpha_grid=(), cv_folds=folds)
    return OracleConfig(eval=probe, families=tuple(cfg.families), c1b_budgets=tuple(cfg.budgets[1:]) or cfg.budgets)


def find_stage0(run_paths: Sequence[Path], stage0_sha256: Sequence[str | None]) -> tuple[Path | None, str | None]:
    """``(checkpoint, None)``: the stage-0 file every run records and whose sha256 matches, or
    ``(None, note)`` saying why there is none."""
    from training.checkpointing import file_sha256

    shas = set(stage0_sha256)
    if len(shas) != 1 or None in shas:
        return None, "the runs record no single stage-0 checkpoint"
    want = shas.pop()
    tried: dict[Path, bool] = {}
    for run in run_paths:
        run = Path(run).resolve()
        try:
            recorded = json.loads((run / "config.json").read_text()).get("stage0")
        except (OSError, ValueError, AttributeError):
            recorded = None
        candidates = [run.parent.parent / "stage0" / "stage0.pt"]
        if isinstance(recorded, str) and recorded:
            candidates = [Path(recorded).absolute(), *(a / recorded for a in run.parents), *candidates]
        for path in candidates:
            if path not in tried:
                tried[path] = path.is_file() and file_sha256(path) == want
            if tried[path]:
                return path, None
    return None, f"the runs' stage-0 checkpoint (sha256 {want[:12]}...) is not on disk"


def _expected(report: dict[str, Any], manifest_sha: str, ocfg: Any, rows: Sequence[str],
              stage0_sha: str | None) -> bool:
    return (report.get("format") == "oracle" and report.get("format_version") == 1
            and (report.get("dataset") or {}).get("manifest_sha256") == manifest_sha
            and report.get("config") == json.loads(json.dumps({**ocfg.to_dict(),
                                                               "eval": ocfg.probe_config(False).to_dict()}))
            and report.get("rows") == ["constant", *rows]
            and (report.get("stage0") or {}).get("sha256") == stage0_sha)


def oracle_report(data: str, out: Path, cfg: EvalConfig, manifest_sha: str, records: Sequence[Any],
                  progress: bool, say: Callable[[str], None]) -> tuple[dict[str, Any], bool, list[str]]:
    """``(report, from_cache, notes)`` of the oracle rows of ``records``' evaluation (module docstring)."""
    from training.checkpointing import file_sha256
    from training.eval.oracle import run_oracle
    from training.eval.oracle_config import ROWS

    notes = []
    stage0, note = find_stage0([r.path for r in records], [r.stage0_sha256 for r in records])
    if note:
        notes.append(f"no true-latent row: {note}")
        log.warning("oracle: %s", notes[-1])
    rows = [r for r in ROWS if r in EVAL_ROWS and (stage0 is not None or r != "paper_Z")]
    ocfg = oracle_config(cfg)
    folder = out / ORACLE_DIR
    stage0_sha = None if stage0 is None else file_sha256(stage0)
    try:
        cached = json.loads((folder / "oracle.json").read_text())
    except (OSError, ValueError):
        cached = None
    if isinstance(cached, dict) and _expected(cached, manifest_sha, ocfg, rows, stage0_sha):
        say(f"oracle rows: cached in {folder}")
        return cached, True, notes
    say(f"oracle rows: computing {', '.join(rows)} into {folder}")
    oracle_log = logging.getLogger("training.eval.oracle")  # its per-row timings are progress lines
    level = oracle_log.level
    if not progress:
        oracle_log.setLevel(max(level, logging.WARNING))
    try:
        return run_oracle(data, folder, ocfg, stage0=stage0, rows=rows, progress=progress), False, notes
    finally:
        oracle_log.setLevel(level)


def oracle_view_scores(report: dict[str, Any], cfg: EvalConfig, kept: Sequence[int],
                       views: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, dict[str, float]]]:
    """``view -> row -> family|'equal_weighted' -> accuracy AUC`` of the report's rows (the constant
    left out: the evaluation scores its own), weighed exactly as the methods' (``views``)."""
    from training.eval.endpoints import budget_auc

    groups = [*cfg.families, "equal_weighted"]
    errors = report["per_quantity_errors_fixed"]  # row -> group -> [K, Q]
    out: dict[str, dict[str, dict[str, float]]] = {}
    for view, weights in views.items():
        out[view] = {}
        for row in report["rows"]:
            if row == "constant":
                continue
            out[view][row] = {}
            for group in groups:
                terms = np.asarray(errors[row][group], dtype=np.float64)[:, list(kept)] * weights["acc"]  # [K, Q]
                auc_weights = (1.0,) if terms.shape[0] == 1 else cfg.auc_weights  # persistence: no budgets
                out[view][row][group] = float(budget_auc(terms.mean(axis=1), auc_weights))
    return out


def checked_oracle_config(cfg: EvalConfig) -> str | None:
    """None, or why the evaluation's config gives no oracle (a one-line note)."""
    try:
        oracle_config(cfg)
    except EvalConfigError as exc:
        return f"no oracle rows: {exc}"
    return None


__all__ = ["EVAL_ROWS", "ORACLE_DIR", "oracle_config", "find_stage0", "oracle_report", "oracle_view_scores",
           "checked_oracle_config"]
