"""The `swarm-data` console script: flags, overrides, one-line errors, refusal, interruption."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from training.cli_data import main
from training.data import open_dataset

SCRIPT = Path(sys.executable).parent / "swarm-data"


def _run(*args: str, **kw) -> subprocess.CompletedProcess:
    assert SCRIPT.exists(), f"console script missing: {SCRIPT} (pip install -e .)"
    return subprocess.run([str(SCRIPT), *args], capture_output=True, text=True, timeout=60, **kw)


@pytest.mark.parametrize("args, fragment", [
    (["--bogus"], "unrecognized arguments: --bogus"),
    (["--steps", "5", "--dry-run"], "steps must be an integer >= 20"),
])
def test_console_script_bad_flags_exit_2_with_one_line(args, fragment):
    proc = _run(*args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("swarm-data: error:") and fragment in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("args, fragment", [
    (["--steps", "many"], "invalid int value"),
    (["--preset", "huge"], "invalid choice"),
    (["--size-ood-sizes", "36,x"], "comma-separated integers"),
    (["--pointmass", "novalue"], "expected KEY=VALUE"),
    (["--train-episodes", "7", "--dry-run"], "cannot be stratified"),
    # a task list that breaks several splits names every one of them, with a count that works
    (["--preset", "smoke", "--tasks", "flocking,formation", "--dry-run"],
     "model_selection: 6 episodes cannot be stratified over 2 tasks x 2 sizes = 4 strata (use a multiple of 4, "
     "e.g. 8); id_test: 6"),
    (["--splits", "train,test", "--dry-run"], "unknown split(s) test"),
    (["--preset", "smoke"], "--out DIR is required"),
])
def test_bad_flags_exit_2_with_one_line(capsys, args, fragment):
    assert main(args) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("swarm-data: error:") and fragment in lines[0], lines


@pytest.mark.parametrize("args, fragment", [
    (["--tasks", "dancing"], "unknown task 'dancing'"),
    (["--ring-graph", "hypercube"], "unknown graph 'hypercube'"),
    (["--pointmass", "warp=9"], "unknown PointMassConfig key(s): warp ("),
    (["--pointmass", "rejoin_prob=3"], "invalid PointMassConfig override"),
    (["--size-ood-sizes", "3", "--size-ood-episodes", "3"], "simulator rejects task=flocking, N=3"),
])
def test_bad_values_exit_2_with_one_line_before_writing(tmp_path, capsys, args, fragment):
    out = tmp_path / "ds"
    assert main(["--preset", "smoke", "--out", str(out), "--no-progress", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0], err
    assert list(tmp_path.iterdir()) == []
    # a dry run refuses the same values, with the same line, instead of printing a plan
    assert main(["--preset", "smoke", "--dry-run", *args]) == 2
    out_and_err = capsys.readouterr()
    assert out_and_err.out == "" and out_and_err.err.strip().splitlines() == err


def test_overrides_reach_the_dataset(tmp_path, capsys):
    out = tmp_path / "ds"
    argv = ["--preset", "smoke", "--out", str(out), "--no-progress", "--seed", "5", "--tasks", "flocking,coverage",
            "--splits", "train,size_ood", "--train-episodes", "4", "--size-ood-sizes", "12",
            "--size-ood-episodes", "2", "--size-ood-graph", "ring", "--steps", "24", "--noise", "0.05",
            "--pointmass", "kick_episode_prob=0"]
    assert main(argv) == 0
    assert "wrote 6 episodes in 2 splits" in capsys.readouterr().out
    ds = open_dataset(out)
    assert ds.splits == ["train", "size_ood"]
    cfg = ds.manifest["config"]
    assert (cfg["seed"], cfg["tasks"], cfg["steps"], cfg["process_noise"]) == (5, ["flocking", "coverage"], 24, 0.05)
    assert ds.manifest["pointmass_config"]["kick_episode_prob"] == 0.0
    assert ds.manifest["pointmass_config"]["process_noise"] == 0.05
    ood = ds.split("size_ood")
    assert [(m.task, m.n_robots, m.graph) for m in ood.episodes] == [("flocking", 12, "ring"), ("coverage", 12, "ring")]
    assert ood.load(1).positions.shape == (24, 12, 2)
    assert [m.task for m in ds.split("train").episodes] == ["flocking", "flocking", "coverage", "coverage"]


def test_existing_folder_needs_force(tmp_path, capsys):
    out = tmp_path / "ds"
    base = ["--preset", "smoke", "--out", str(out), "--no-progress", "--splits", "ring", "--ring-sizes", "6",
            "--ring-episodes", "3"]
    assert main(base) == 0
    before = (out / "manifest.json").read_bytes()
    capsys.readouterr()
    assert main(base) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "already exists (use --force" in err[0]
    assert (out / "manifest.json").read_bytes() == before
    assert main([*base, "--force", "--seed", "2"]) == 0
    assert json.loads((out / "manifest.json").read_text())["config"]["seed"] == 2
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


def test_dry_run_prints_the_plan_without_writing(tmp_path, capsys):
    assert main(["--preset", "paper", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "total 267 episodes of 200 frames" in out
    assert "size_ood" in out and "coverage/N108: 3" in out


def test_sigterm_mid_run_leaves_nothing(tmp_path):
    out = tmp_path / "ds"
    # 10x the paper's train split: generation takes long enough that the signal lands mid-run
    # even on an idle machine (the paper preset alone finishes in ~3 s).
    proc = subprocess.Popen([str(SCRIPT), "--preset", "paper", "--train-episodes", "1200", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    # Wait until the temporary folder exists, i.e. generation is under way.
    while not any(p.name.startswith("ds.tmp-") for p in tmp_path.iterdir()):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    time.sleep(0.3)
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "interrupted" in err.splitlines()[-1]
    assert list(tmp_path.iterdir()) == []
