"""Kill -9 during an epoch, rerun the same command: the run continues and ends bitwise identical."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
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


def test_a_sharded_run_resumes_bitwise_and_stops_promptly_on_sigterm(data_dir):
    """At --threads 2 every batch runs as two shards on worker threads (whatever the environment's
    thread count, so this covers the path CI takes by default and local OMP_NUM_THREADS=1 runs do
    not): kill -9 and rerun gives the uninterrupted run's weights bitwise; SIGTERM while the main
    thread waits on the shards exits 130 within seconds and leaves a resumable run."""
    root, data = data_dir, str(data_dir / "data")
    stage0_args = ["stage0", "--preset", "smoke", "--data", data, "--seed", "3", *TINY, "--set", "epochs=1"]
    assert _swarm_train([*stage0_args, "--out", str(root / "sharded_s0")]).returncode == 0
    base = ["stage1", "--preset", "smoke", "--data", data, "--stage0", str(root / "sharded_s0" / "stage0.pt"),
            "--method", "cs-jepa", "--seed", "4", *TINY, "--threads", "2"]
    stage1_args = [*base, "--set", "epochs=2"]
    straight = _swarm_train([*stage1_args, "--out", str(root / "sharded_straight")])
    assert straight.returncode == 0, straight.stderr
    assert _swarm_train([*stage1_args, "--out", str(root / "sharded_killed")], kill_at="1:1").returncode == -signal.SIGKILL
    assert _swarm_train([*stage1_args, "--out", str(root / "sharded_killed")]).returncode == 0
    assert _log(root / "sharded_straight" / "log.jsonl") == _log(root / "sharded_killed" / "log.jsonl")
    assert all(record["threads"] == 2 for record in _log(root / "sharded_straight" / "log.jsonl"))
    a = torch.load(root / "sharded_straight" / "deploy.pt", weights_only=True)["state_dict"]
    b = torch.load(root / "sharded_killed" / "deploy.pt", weights_only=True)["state_dict"]
    assert _states_equal(a, b)

    out = root / "sharded_sigterm"
    long_args = [*base, "--set", "epochs=200", "--out", str(out), "--no-progress"]
    env = {k: v for k, v in os.environ.items() if k != KILL_ENV}
    child = subprocess.Popen([sys.executable, "-m", "training.cli_train", *long_args], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not ((out / "log.jsonl").exists() and (out / "log.jsonl").read_text().count("\n") >= 1):
            assert child.poll() is None and time.monotonic() < deadline, "no epoch finished"
            time.sleep(0.05)
        child.send_signal(signal.SIGTERM)  # mid-epoch: the main thread is waiting on the shards
        sent = time.monotonic()
        _, stderr = child.communicate(timeout=20)
        assert child.returncode == 130, stderr
        assert time.monotonic() - sent < 10
        assert "interrupted (rerun the same command to resume)" in stderr
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()
    assert (out / "last.pt").exists() and len(_log(out / "log.jsonl")) >= 1


def test_restoring_a_resume_state_puts_every_global_generator_back():
    # Training draws nothing from the global generators today (batch order is seeded from
    # (seed, epoch)), so the bitwise resume tests cannot see whether they are restored: this does.
    import random

    from training.checkpointing import capture_rng_state, restore_training_state

    model = torch.nn.Linear(2, 2)
    optimizer = torch.optim.Adam(model.parameters())
    resume = {"state": {"model": model.state_dict(), "optimizer": optimizer.state_dict()}, "rng": capture_rng_state()}
    expected = (torch.rand(3), np.random.rand(3), random.random())
    torch.rand(5), np.random.rand(5), random.random()  # the generators move on
    restore_training_state(model, optimizer, resume, "resume.pt")
    again = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(again[0], expected[0]) and np.array_equal(again[1], expected[1]) and again[2] == expected[2]
