"""The committed closed-loop fault matrix: its report is what the committed run summaries give."""
from __future__ import annotations

import json
from pathlib import Path

from training.faults.report import table_markdown
from training.faults.runs import episode_rows, finished_summary, matrix_cells
from training.faults.settings import FaultsConfig
from training.faults.study import faults_study

ROOT = Path(__file__).resolve().parents[1] / "results" / "faults-v1"


def test_committed_faults_report_recomputes_from_its_runs():
    committed = json.loads((ROOT / "report" / "results.json").read_text())
    meta = committed["meta"]
    cfg = FaultsConfig.from_dict(meta["faults_config"])
    seeds = meta["seeds"]
    assert meta["world"] == "v1" and len(seeds) >= 8 and not meta["unrepeatable_runs"]
    rows = []
    for cell in matrix_cells(cfg, seeds):
        summary = finished_summary(ROOT / "runs" / cell.name, cfg.episodes)
        assert summary is not None, cell.name
        assert summary["controller"] == cell.controller and summary["robots"] == cell.robots
        rows.extend(episode_rows(cell, summary))
    assert rows == committed["rows"]
    study = faults_study(rows, seeds, [c for c in cfg.controllers if c != "cs-jepa"], n_resamples=cfg.n_resamples,
                         seed=cfg.stats_seed)
    assert table_markdown(study, rows) == (ROOT / "report" / "table.md").read_text()
    for method in cfg.planning_controllers:
        for seed in seeds:
            manifest = json.loads((ROOT / "planners" / f"{method}-seed{seed}" / "manifest.json").read_text())
            assert manifest["method"] == method and manifest["seed"] == seed and manifest["world"] == "v1"
