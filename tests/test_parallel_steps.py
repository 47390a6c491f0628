"""Child-process step runner of ``swarm-experiment --jobs``: results, failure, interrupt cleanup."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from training.parallel_steps import ChildStep, run_child_steps


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_steps_run_side_by_side_and_report_exit_codes(tmp_path):
    steps = [ChildStep("ok", "json.tool", ("--help",), tmp_path / "ok.log"),
             ChildStep("bad", "json.tool", ("--no-such-flag",), tmp_path / "bad.log")]
    codes = run_child_steps(steps, jobs=2, say=lambda _: None)
    assert codes["ok"] == 0 and codes["bad"] != 0
    assert "usage" in (tmp_path / "ok.log").read_text().lower()
    assert "no-such-flag" in (tmp_path / "bad.log").read_text()


def test_a_failure_stops_launching_new_steps(tmp_path):
    steps = [ChildStep("bad", "json.tool", ("--no-such-flag",), tmp_path / "bad.log"),
             ChildStep("never", "json.tool", ("--help",), tmp_path / "never.log")]
    codes = run_child_steps(steps, jobs=1, say=lambda _: None)
    assert list(codes) == ["bad"] and not (tmp_path / "never.log").exists()


def test_interrupt_stops_every_child(tmp_path):
    pids: list[int] = []

    def say(message: str) -> None:
        if "started" in message:
            pids.append(int(message.split("pid ")[1].split(",")[0]))
            if len(pids) == 2:
                raise KeyboardInterrupt

    sleeper = ("-n", "1", "-r", "1", "import time; time.sleep(60)")
    steps = [ChildStep(f"sleep{i}", "timeit", sleeper, tmp_path / f"s{i}.log") for i in range(3)]
    with pytest.raises(KeyboardInterrupt):
        run_child_steps(steps, jobs=2, say=say)
    assert len(pids) == 2 and not any(_alive(pid) for pid in pids)
    assert not (tmp_path / "s2.log").exists()


def test_jobs_must_be_positive(tmp_path):
    with pytest.raises(ValueError, match="jobs"):
        run_child_steps([], jobs=0, say=print)


_RUNNER = """
import sys
from pathlib import Path
from training.parallel_steps import ChildStep, run_child_steps
out = Path(sys.argv[1])
sleeper = ("-n", "1", "-r", "1", "import time; time.sleep(60)")
steps = [ChildStep(f"sleep{i}", "timeit", sleeper, out / f"s{i}.log") for i in range(2)]
def say(message):
    print(message, flush=True)
try:
    run_child_steps(steps, jobs=2, say=say)
except KeyboardInterrupt as exc:
    print(f"stopped: {type(exc).__name__}", flush=True)
    sys.exit(130)
"""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_or_sighup_to_the_runner_stops_every_child(tmp_path, sig):
    # The runner ignores SIGINT here, as it does when a non-interactive shell starts it in the
    # background; a plain `kill PID` must still stop the children (they live in their own sessions).
    runner = subprocess.Popen([sys.executable, "-c", _RUNNER, str(tmp_path)], stdout=subprocess.PIPE, text=True,
                              start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        pids = []
        while len(pids) < 2:
            line = runner.stdout.readline()
            assert line, "runner exited before starting both children"
            if "started" in line:
                pids.append(int(line.split("pid ")[1].split(",")[0]))
        runner.send_signal(sig)
        rest, _ = runner.communicate(timeout=30)
        assert runner.returncode == 130 and "stopped: Terminated" in rest
        deadline = time.monotonic() + 5
        while any(_alive(pid) for pid in pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(pid) for pid in pids)
    finally:
        if runner.poll() is None:
            os.killpg(runner.pid, signal.SIGKILL)
            runner.wait()
