"""Kill -9 during an epoch, rerun the same command: the run continues and ends bitwise identical."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest
import torch

from training.checkpointing import KILL_ENV
from training.data.config import smoke
from training.data.writer import write_dataset

TINY = ["--set", "max_train_episodes=2", "--set", "max_selection_episodes=2", "--set", "batch_size=32"]


def _swarm_train(args: list[str], kill_at: str | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != KILL_ENV}
    if kill_at is not None:
        env[KILL_ENV] = kill_at
    return subprocess.run([sys.executable, "-m", "training.cli_train", *args, "--no-progress"],
                          env=env, capture_output=True, text=True, timeout=240)


def _states_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _log(path) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k != "seconds"}
            for line in path.read_text().splitlines()]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    write_dataset(smoke(), root / "data", progress=False)
    return root


def test_stage0_and_stage1_resume_after_sigkill_bitwise(data_dir):
    root, data = data_dir, str(data_dir / "data")
    stage0_args = ["stage0", "--preset", "smoke", "--data", data, "--seed", "3", *TINY]
    straight0 = _swarm_train([*stage0_args, "--out", str(root / "s0_straight")])
    assert straight0.returncode == 0, straight0.stderr
    killed0 = _swarm_train([*stage0_args, "--out", str(root / "s0_killed")], kill_at="1:1")
    assert killed0.returncode == -signal.SIGKILL
    assert not (root / "s0_killed" / "stage0.pt").exists() and (root / "s0_killed" / "stage0_last.pt").exists()
    resumed0 = _swarm_train([*stage0_args, "--out", str(root / "s0_killed")])
    assert resumed0.returncode == 0, resumed0.stderr
    a = torch.load(root / "s0_straight" / "stage0.pt", weights_only=False)["state"]
    b = torch.load(root / "s0_killed" / "stage0.pt", weights_only=False)["state"]
    for part in ("context_encoder", "target_encoder"):
        assert _states_equal(a[part], b[part]), part

    stage0 = str(root / "s0_straight" / "stage0.pt")
    stage1_args = ["stage1", "--preset", "smoke", "--data", data, "--stage0", stage0, "--method", "future-recon",
                   "--seed", "2", "--set", "epochs=2", *TINY]
    straight = _swarm_train([*stage1_args, "--out", str(root / "straight")])
    assert straight.returncode == 0, straight.stderr
    killed = _swarm_train([*stage1_args, "--out", str(root / "killed")], kill_at="1:1")
    assert killed.returncode == -signal.SIGKILL
    assert len(_log(root / "killed" / "log.jsonl")) == 1  # only epoch 0 completed
    assert not (root / "killed" / "deploy.pt").exists()
    resumed = _swarm_train([*stage1_args, "--out", str(root / "killed")])
    assert resumed.returncode == 0, resumed.stderr
    assert "resumed at epoch 1" in resumed.stdout

    assert _log(root / "straight" / "log.jsonl") == _log(root / "killed" / "log.jsonl")
    for name in ("last.pt", "best.pt"):
        a = torch.load(root / "straight" / name, weights_only=False)
        b = torch.load(root / "killed" / name, weights_only=False)
        assert a["epoch"] == b["epoch"]
        differ = [k for k in a["state"]["model"] if not torch.equal(a["state"]["model"][k], b["state"]["model"][k])]
        assert not differ, (name, differ)
    a = torch.load(root / "straight" / "deploy.pt", weights_only=True)
    b = torch.load(root / "killed" / "deploy.pt", weights_only=True)
    assert _states_equal(a["state_dict"], b["state_dict"])

    again = _swarm_train([*stage1_args, "--out", str(root / "killed")])
    assert again.returncode == 0 and "already finished" in again.stdout


def test_resume_state_is_repeatable_and_a_thread_change_is_reported(data_dir):
    """Two identical runs save the same RNG state in their resume file (the global RNGs are seeded
    from the run seed); a resume at another thread count warns; a dead writer's temp file goes."""
    root, data = data_dir, str(data_dir / "data")
    args = ["stage0", "--preset", "smoke", "--data", data, "--seed", "5", *TINY, "--set", "epochs=2"]
    first = _swarm_train([*args, "--out", str(root / "rng_a"), "--threads", "1"])
    second = _swarm_train([*args, "--out", str(root / "rng_b"), "--threads", "1"])
    assert first.returncode == second.returncode == 0, first.stderr + second.stderr
    a = torch.load(root / "rng_a" / "stage0_last.pt", weights_only=False)
    b = torch.load(root / "rng_b" / "stage0_last.pt", weights_only=False)
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"]) and a["rng"]["python"] == b["rng"]["python"]
    assert a["threads"] == 1 and all(record["threads"] == 1 for record in _log(root / "rng_a" / "stage0_log.jsonl"))

    killed = root / "threads"
    assert _swarm_train([*args, "--out", str(killed), "--threads", "1"], kill_at="1:1").returncode == -signal.SIGKILL
    stale = killed / ".stage0.pt.dead.tmp"  # what a writer killed mid-save leaves
    stale.write_bytes(b"partial")
    resumed = _swarm_train([*args, "--out", str(killed), "--threads", "2"])
    assert resumed.returncode == 0, resumed.stderr
    assert "ran at 1 torch thread(s), this resume at 2" in resumed.stderr
    assert not stale.exists()
    assert [r["threads"] for r in _log(killed / "stage0_log.jsonl")] == [1, 2]
