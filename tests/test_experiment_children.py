"""``swarm-experiment --jobs J`` children die with the runner, even when it is SIGKILLed (no clean-up
of its own runs then): each child arms PR_SET_PDEATHSIG (Linux) before it execs, and one whose parent
is already gone when it arms it ends itself. Stand-in children sleep; an intermediate process plays
the runner."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from training.parallel_steps import die_with_parent

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux-only")
REPO = Path(__file__).resolve().parents[1]


def _alive(pid: int) -> bool:
    """Running (a zombie awaiting a reaper that may never come, in a container, is dead)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def _kill_runner_and_watch(script: str, *args: str) -> None:
    """Start ``python -c script args`` (which prints ``child PID`` once its child runs), SIGKILL it,
    and assert that its child is gone within a few seconds; nothing is left running."""
    runner = subprocess.Popen([sys.executable, "-c", script, *args], stdout=subprocess.PIPE, text=True,
                              cwd=REPO, start_new_session=True)
    child = None
    try:
        for line in runner.stdout:
            if line.startswith("child "):
                child = int(line.split()[1])
                break
        assert child is not None, "the runner exited before starting its child"
        time.sleep(0.3)
        assert _alive(child)
        runner.kill()
        runner.wait(timeout=10)
        deadline = time.monotonic() + 5
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child), "the child outlived its SIGKILLed parent"
    finally:
        if runner.poll() is None:
            runner.kill()
            runner.wait()
        if child is not None and _alive(child):
            os.kill(child, signal.SIGKILL)
        runner.stdout.close()


_PREEXEC_RUNNER = """
import functools, os, subprocess, sys, time
from training.parallel_steps import die_with_parent
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"],
                         preexec_fn=functools.partial(die_with_parent, os.getpid()))
print(f"child {child.pid}", flush=True)
time.sleep(60)
"""


def test_die_with_parent_as_a_preexec_fn_kills_the_child_with_its_parent():
    _kill_runner_and_watch(_PREEXEC_RUNNER)


_STEP_RUNNER = """
import sys
from pathlib import Path
from training.parallel_steps import ChildStep, run_child_steps
step = ChildStep("sleep", "timeit", ("-n", "1", "-r", "1", "import time; time.sleep(30)"), Path(sys.argv[1]))
def say(message):
    if "started (pid " in message:
        print(f"child {message.split('pid ')[1].split(',')[0]}", flush=True)
run_child_steps([step], jobs=1, say=say)
"""


def test_a_child_step_dies_with_a_sigkilled_runner(tmp_path):
    _kill_runner_and_watch(_STEP_RUNNER, str(tmp_path / "sleep.log"))


def test_a_child_whose_parent_is_already_gone_ends_itself():
    # Parent pid 1 is not this child's parent: as if the runner had died before the child armed the
    # signal (the child would have been reparented), so it must end itself rather than run on.
    done = subprocess.run([sys.executable, "-c", "import time; time.sleep(30)"], timeout=20,
                          preexec_fn=lambda: die_with_parent(1))
    assert done.returncode == -signal.SIGTERM, done
