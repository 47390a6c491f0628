"""`swarm-run --agent RUN/last.pt` and `swarm-train stage1 --stage0 <truncated file>`, run as
commands: exit 2 with exactly one plain stderr line saying what the file is and what to pass
instead (no torch warning, no escape codes)."""

from __future__ import annotations

import subprocess
import sys

from agents import Agent
from training.checkpointing import atomic_save, capture_rng_state


def _stderr_line(args: list[str], cwd) -> str:
    proc = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=120, cwd=cwd)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "\x1b" not in proc.stderr and "Warning" not in proc.stderr, proc.stderr
    return lines[0]


def test_swarm_run_given_a_resume_checkpoint_names_deploy_pt(tmp_path):
    run = tmp_path / "RUN"
    run.mkdir()
    atomic_save({"kind": "stage1-epoch", "config": {}, "epoch": 0, "state": {"model": Agent(seed=0).state_dict()},
                 "log": [], "rng": capture_rng_state(), "threads": 1}, run / "last.pt")
    line = _stderr_line(["swarm_runtime.run_cli", "--agent", str(run / "last.pt"), "--out", str(tmp_path / "out")],
                        tmp_path)
    assert line == (f"swarm-run: error: {run / 'last.pt'} is a stage-1 resume checkpoint (kind 'stage1-epoch'), "
                    f"not a deploy checkpoint: pass {run / 'deploy.pt'}")
    assert not (tmp_path / "out").exists()


def test_swarm_train_given_a_truncated_stage0_says_so(tmp_path, smoke_data_dir):
    good = tmp_path / "stage0.pt"
    atomic_save({"kind": "stage0", "state": {"x": Agent(seed=0).state_dict()}}, good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    line = _stderr_line(["training.cli_train", "stage1", "--preset", "smoke", "--data", str(smoke_data_dir),
                         "--method", "cs-jepa", "--seed", "0", "--out", str(tmp_path / "r"),
                         "--stage0", str(truncated), "--no-progress"], tmp_path)
    assert line == (f"swarm-train: error: cannot read checkpoint {truncated}: truncated, or not a torch checkpoint "
                    f"(no complete zip archive): pass the stage0.pt that `swarm-train stage0` wrote (RUN/stage0.pt)")
