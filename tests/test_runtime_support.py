"""Helpers of the runtime tests (no tests here): start `swarm-run` in its own process group and
always kill that group (and every pid it recorded) at teardown."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


class SwarmRun:
    """One `swarm-run` subprocess in its own session / process group."""

    def __init__(self, out: Path, *args: str, quiet: bool = True, stderr=subprocess.PIPE):
        self.out = out
        cmd = [sys.executable, "-m", "swarm_runtime.run_cli", "--out", str(out), *(["--quiet"] if quiet else []), *args]
        self.proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE,
                                     stderr=stderr, text=True)

    def wait_for(self, predicate, timeout: float = 60.0, what: str = "condition") -> None:
        """Poll ``predicate()`` until true; fail the test on timeout or if the run ended first."""
        deadline = time.monotonic() + timeout
        while not predicate():
            if self.proc.poll() is not None:
                out, err = self.proc.communicate()
                pytest.fail(f"swarm-run ended before {what}: rc {self.proc.returncode}\n{out}\n{err[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"timed out waiting for {what}")
            time.sleep(0.05)

    def pids(self) -> dict:
        """pids.json of the run (waits for it)."""
        path = self.out / "pids.json"
        self.wait_for(path.exists, what="pids.json")  # written atomically: whole once it exists
        return json.loads(path.read_text())

    def started_bus(self) -> tuple:
        """Once the first 10 model steps are saved: (router port, the run's keys, its run hash)."""
        from swarm_runtime import codec
        from swarm_runtime.bus import Keys

        self.pids()
        self.wait_for(self.saved_steps, what="10 model steps")
        cfg = json.loads((self.out / "config.json").read_text())
        return cfg["port"], Keys(cfg["run_id"]), codec.run_hash(cfg["run_id"])

    def client(self, role: str):
        """A Zenoh session on the live run's router as ``role`` (``bus_auth.robot_role(i)``, ``SERVER``,
        ``RECORDER``), with that role's credentials (``bus_auth.run_credentials``); the caller closes it."""
        from swarm_runtime.bus import open_client
        from swarm_runtime.bus_auth import run_credentials

        cfg = json.loads((self.out / "config.json").read_text())
        return open_client(cfg["port"], credentials=run_credentials(self.out, role))

    def saved_steps(self) -> bool:
        """True once the server saved the first partial episode record (>= 10 model steps)."""
        return (self.out / "episodes" / "episode_000.npz").exists()

    def finish(self, timeout: float = 120.0) -> tuple[int, str, str]:
        """Wait for the run to end; returns (rc, stdout, stderr)."""
        out, err = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, out, err

    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())

    def kill_all(self) -> None:
        """SIGKILL the process group and every pid the run recorded."""
        with_pids = []
        path = self.out / "pids.json"
        if path.exists():
            try:
                data = json.loads(path.read_text())
                with_pids = [data["router"], data["server"], *data["robots"].values()]
            except (ValueError, KeyError):
                pass
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        for pid in with_pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        if self.proc.poll() is None:
            self.proc.wait(5)


def pid_alive(pid: int) -> bool:
    """Whether a process exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.fixture
def swarm(tmp_path):
    """Factory ``swarm(name, *args) -> SwarmRun``; every run is killed at teardown."""
    runs: list[SwarmRun] = []

    def start(name: str, *args: str, **kw) -> SwarmRun:
        run = SwarmRun(tmp_path / name, *args, **kw)
        runs.append(run)
        return run

    yield start
    for run in runs:
        run.kill_all()
