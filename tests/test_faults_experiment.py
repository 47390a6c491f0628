"""swarm-experiment faults end to end through real swarm-runs: a small smoke matrix runs, its table
has every row, a killed experiment resumes to the same table, bad settings are one-line errors.

The planners are written like trained ones (tests/planner_support.py) so that no training runs;
the matrix is the smoke preset cut to one swarm size, two conditions and two controllers."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from planner_support import write_planner
from training.cli_experiment import main

SEEDS = (0, 1)
MATRIX = ("--set", "robots=5", "--set", "conditions=clean,loss", "--set", "controllers=cs-jepa,nominal")


def _cohort(root: Path) -> Path:
    """A cohort folder the experiment only reads its world from (the planners exist already)."""
    (root / "data").mkdir(parents=True)
    (root / "data" / "manifest.json").write_text(json.dumps({"config": {"world": "v2"}}))
    return root


def _experiment(out: Path, cohort: Path, *extra: str, timeout: float = 400) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "training.cli_experiment", "faults", "--preset", "smoke",
                           "--seeds", str(len(SEEDS)), "--cohort", str(cohort), "--out", str(out), *MATRIX, *extra,
                           "--no-progress"], capture_output=True, text=True, timeout=timeout, env=env, check=False)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    cohort, out = _cohort(root / "cohort"), root / "exp"
    for seed in SEEDS:
        write_planner(out / "planners" / f"cs-jepa-seed{seed}", seed=seed)
    proc = _experiment(out, cohort)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out, cohort


def test_smoke_matrix_table_has_every_row(finished):
    out, _ = finished
    table = (out / "report" / "table.md").read_text()
    for scope in ("Pooled", "clean", "loss", "N = 5"):
        for outcome in ("Composite utility", "Task score", "Connectivity", "Near-collision frames"):
            assert f"| {scope} | {outcome} | Nominal |" in table, (scope, outcome)
    assert "| Composite utility | Nominal |" in table and "+.03324" in table  # Table V with the paper's
    results = json.loads((out / "report" / "results.json").read_text())
    assert len(results["rows"]) == (len(SEEDS) + 1) * 2  # (2 planner seeds + nominal) x 2 conditions x 1 episode
    assert not results["meta"]["unrepeatable_runs"]
    assert all(r["all_agree"] is None for r in results["rows"] if r["controller"] == "nominal")
    assert (out / "report" / "utility.png").stat().st_size > 0
    assert {p.name for p in (out / "report").glob("trajectory-*.png")} == {"trajectory-cs-jepa.png",
                                                                          "trajectory-nominal.png"}


def test_killed_experiment_resumes_to_the_same_table(finished):
    out, cohort = finished
    table = (out / "report" / "table.md").read_text()
    rows = json.loads((out / "report" / "results.json").read_text())["rows"]
    kept = out / "runs" / "n5-clean" / "nominal" / "summary.json"
    kept_mtime = kept.stat().st_mtime_ns
    # One run gone and one cut short (no summary): both run again, bit for bit, nothing else does.
    removed = out / "runs" / "n5-loss" / "cs-jepa-seed1"
    subprocess.run(["rm", "-r", str(removed)], check=True)
    (out / "runs" / "n5-loss" / "nominal" / "summary.json").unlink()
    proc = _experiment(out, cohort)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (removed / "summary.json").is_file() and kept.stat().st_mtime_ns == kept_mtime
    assert json.loads((out / "report" / "results.json").read_text())["rows"] == rows
    assert (out / "report" / "table.md").read_text() == table
    assert "done earlier, skipped" in proc.stderr


def test_other_settings_on_resume_are_refused(finished, capsys):
    out, cohort = finished
    code = main(["faults", "--preset", "smoke", "--seeds", "2", "--cohort", str(cohort), "--out", str(out),
                 *MATRIX, "--set", "steps=13"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "other settings" in err


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "1"], "--seeds >= 2"),
    (["--seeds", "2", "--set", "bogus=1"], "unknown faults config key: bogus"),
    (["--seeds", "2", "--set", "robots=4"], "needs at least 5 robots"),
    (["--seeds", "2", "--set", "run_set=fault.loss_prob=2"], "loss_prob=2.0 must lie in [0, 1]"),
    (["--seeds", "2", "--set", "controllers=nominal"], "cs-jepa and at least one comparator"),
])
def test_bad_settings_are_one_line_errors(tmp_path, capsys, argv, message):
    code = main(["faults", "--preset", "smoke", "--out", str(tmp_path / "exp"), *argv])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "exp").exists()
