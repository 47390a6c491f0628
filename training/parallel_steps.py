"""Run independent CLI steps (stage-1 trainings) as child processes, a few at a time.

Each child is ``python -m <module> <argv...>`` in its own process group with its output in a log
file, so a laptop with C cores can train ``jobs`` seeds side by side (each with C // jobs torch
threads; the caller passes ``--threads``). On Ctrl-C or any failure the remaining children get
SIGINT, then SIGTERM, then SIGKILL by PID; nothing is left running. SIGTERM and SIGHUP to the
runner count as Ctrl-C: the children run in their own sessions, so without this a ``kill`` of the
runner (or a closed terminal) would orphan them, and a runner started in the background by a
non-interactive shell ignores SIGINT. Training steps resume from their own ``last.pt``, so an
interrupted child loses at most its current epoch.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from training.termination import terminate_as_interrupt

_POLL_S = 0.5
_GRACE_S = 5.0


@dataclass(frozen=True)
class ChildStep:
    """One step: a display name, ``python -m module argv...``, and where its output goes."""

    name: str
    module: str
    argv: tuple[str, ...]
    log: Path


def _stop(process: subprocess.Popen) -> None:
    """SIGINT, then SIGTERM, then SIGKILL (each after a grace period) to the child's group."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        if process.poll() is not None:
            return
        try:
            os.killpg(process.pid, sig)
        except ProcessLookupError:
            return
        try:
            process.wait(timeout=_GRACE_S)
        except subprocess.TimeoutExpired:
            continue


def run_child_steps(steps: Sequence[ChildStep], jobs: int, say: Callable[[str], None],
                    finished: Callable[[str, float], None] = lambda name, seconds: None) -> dict[str, int]:
    """Run ``steps`` with at most ``jobs`` at once; returns {name: exit code}. ``finished(name,
    seconds)`` is called as each step succeeds. The first failure stops launching new steps
    (running ones finish); KeyboardInterrupt, SIGTERM or SIGHUP stops every child and is re-raised
    (SIGTERM/SIGHUP as training.termination.Terminated)."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    with terminate_as_interrupt():
        return _run(steps, jobs, say, finished)


def _run(steps: Sequence[ChildStep], jobs: int, say: Callable[[str], None],
         finished: Callable[[str, float], None]) -> dict[str, int]:
    pending = list(steps)
    running: dict[str, tuple[subprocess.Popen, float, object]] = {}
    codes: dict[str, int] = {}
    try:
        while pending or running:
            failed = any(code != 0 for code in codes.values())
            while pending and len(running) < jobs and not failed:
                step = pending.pop(0)
                step.log.parent.mkdir(parents=True, exist_ok=True)
                handle = step.log.open("ab")
                process = subprocess.Popen([sys.executable, "-m", step.module, *step.argv], stdout=handle,
                                           stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                           start_new_session=True)
                running[step.name] = (process, time.perf_counter(), handle)
                say(f"{step.name}: started (pid {process.pid}, log {step.log})")
            if failed and not running:
                break
            for name, (process, started, handle) in list(running.items()):
                code = process.poll()
                if code is None:
                    continue
                handle.close()
                del running[name]
                codes[name] = code
                seconds = time.perf_counter() - started
                state = "finished" if code == 0 else f"FAILED (exit {code})"
                say(f"{name}: {state} in {seconds:.1f} s")
                if code == 0:
                    finished(name, seconds)
            time.sleep(_POLL_S)
    finally:
        for process, _, handle in running.values():
            _stop(process)
            handle.close()
    return codes


__all__ = ["ChildStep", "run_child_steps"]
