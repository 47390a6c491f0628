"""Run independent CLI steps (stage-1 trainings) as child processes, a few at a time.

Each child is ``python -m <module> <argv...>`` in its own process group with its output in a log
file, so a laptop with C cores can train ``jobs`` seeds side by side (each with C // jobs torch
threads; the caller passes ``--threads``). On Ctrl-C or any failure the remaining children get
SIGINT, then SIGTERM, then SIGKILL by PID; nothing is left running. SIGTERM and SIGHUP to the
runner count as Ctrl-C: the children run in their own sessions, so without this a ``kill`` of the
runner (or a closed terminal) would orphan them, and a runner started in the background by a
non-interactive shell ignores SIGINT. A ``kill -9`` of the runner runs none of its clean-up, so on
Linux each child also asks the kernel for SIGTERM when the runner dies (``die_with_parent``).
Training steps resume from their own ``last.pt``, so an
interrupted child loses at most its current epoch.
"""
from __future__ import annotations

import ctypes
import functools
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from swarm_common.termination import terminate_as_interrupt

_POLL_S = 0.5
_GRACE_S = 5.0
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


@dataclass(frozen=True)
class ChildStep:
    """One step: a display name, ``python -m module argv...``, and where its output goes."""

    name: str
    module: str
    argv: tuple[str, ...]
    log: Path


@functools.lru_cache(maxsize=1)
def _prctl():
    """libc's ``prctl`` on Linux, else None; resolved in the runner, so a forked child only calls it."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    prctl.restype = ctypes.c_int
    return prctl


def die_with_parent(parent_pid: int) -> None:
    """In a child (a ``preexec_fn``): have Linux send it SIGTERM when ``parent_pid``, its parent,
    dies, even by SIGKILL; a no-op elsewhere. Without it a killed ``swarm-experiment --jobs`` left
    its trainers writing into run folders that a rerun then trained again. A parent that died
    before the call would never send the signal, so that is checked right after arming it.
    (The signal follows the forking thread: the runner forks from its main thread.)"""
    prctl = _prctl()
    if prctl is None or prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
        return  # not Linux, or a kernel that refuses: the child runs unguarded
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGTERM)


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
    (SIGTERM/SIGHUP as swarm_common.termination.Terminated)."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    with terminate_as_interrupt():
        return _run(steps, jobs, say, finished)


def _run(steps: Sequence[ChildStep], jobs: int, say: Callable[[str], None],
         finished: Callable[[str, float], None]) -> dict[str, int]:
    pending = list(steps)
    running: dict[str, tuple[subprocess.Popen, float, object]] = {}
    _prctl()  # resolved here, not in a forked child
    guard = functools.partial(die_with_parent, os.getpid())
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
                                           start_new_session=True, preexec_fn=guard)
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
