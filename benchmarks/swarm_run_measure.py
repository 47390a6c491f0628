"""Measuring one `swarm-run` from outside: CPU time per process, by role, and a run in a subprocess.

Shared by the runtime benchmarks (``bench_runtime``, ``bench_bus_floor``, ``bench_planner_runtime``,
``bench_runtime_bound``). CPU is read from ``/proc`` (Linux): clock ticks per process from
``/proc/<pid>/stat``, nanoseconds per thread from ``/proc/<pid>/task/*/schedstat``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from swarm_runtime.server_node import SAVE_EVERY as _SAVE_EVERY  # the record is rewritten this often

_CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def proc_stat_fields(pid: int | str) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name (field 3 of proc(5) first), or
    None if the process is gone."""
    try:
        with open(f"/proc/{pid}/stat") as handle:
            return handle.read().rsplit(")", 1)[1].split()
    except OSError:  # exited meanwhile
        return None


def cpu_seconds(fields: list[str]) -> float:
    """User + system CPU seconds (all threads) from ``proc_stat_fields``."""
    return (int(fields[11]) + int(fields[12])) / _CLOCK_TICKS


def _session_cpu(session: int) -> dict[int, float]:
    """CPU seconds (user + system, all threads) of every live process in ``session``, by pid."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        fields = proc_stat_fields(entry)
        if fields is not None and int(fields[3]) == session:  # fields[3]: the session id (field 6 of proc(5))
            out[int(entry)] = cpu_seconds(fields)
    return out


def _cpu_per_step(out: Path, proc: subprocess.Popen, steps: int) -> dict[int, float] | None:
    """Poll while the run goes: CPU seconds per pid spent between the record saves of model steps
    10 and ``steps - 10`` (steady state: start-up, warm-up and shutdown excluded), per model step."""
    record = out / "episodes" / "episode_000.npz"
    saves, last_mtime, first, last = 0, None, None, None
    while proc.poll() is None:
        try:
            mtime = record.stat().st_mtime_ns
        except OSError:
            mtime = None
        if mtime is not None and mtime != last_mtime:
            last_mtime, saves = mtime, saves + 1
            if saves == 1:
                first = _session_cpu(proc.pid)
            elif saves * _SAVE_EVERY == steps - _SAVE_EVERY:
                last = _session_cpu(proc.pid)
        time.sleep(0.02)
    if first is None or last is None:
        return None
    window = steps - 2 * _SAVE_EVERY
    return {pid: (cpu - first.get(pid, 0.0)) / window for pid, cpu in last.items()}


def cpu_by_role(out: Path, per_pid: dict[int, float]) -> dict[str, float]:
    """Per-model-step CPU seconds grouped by role (robots, server, router, launcher = recorder)."""
    pids = json.loads((out / "pids.json").read_text())
    robots = set(pids["robots"].values())
    roles = {"robots": 0.0, "server": 0.0, "router": 0.0, "launcher": 0.0, "other": 0.0}
    for pid, cpu in per_pid.items():
        role = "robots" if pid in robots else next((k for k in ("server", "router", "launcher") if pids.get(k) == pid),
                                                   "other")
        roles[role] += cpu
    return roles


SWARM_RUN = ("-m", "swarm_runtime.run_cli")
"""How ``run_swarm`` starts `swarm-run` (python arguments before the flags)."""


def run_swarm(out: Path, robots: int, clock: str, steps: int, faults: str = "combined", *,
              cpu: bool = False, entry: tuple[str, ...] = SWARM_RUN, flags: tuple[str, ...] = ()) -> dict:
    """One `swarm-run` in a subprocess (its own session); returns summary, server and launch figures,
    and with ``cpu`` the steady-state CPU per model step by role (``cpu_per_step``, seconds).
    ``entry``: the python arguments that start it (another script taking swarm-run's flags);
    ``flags``: more swarm-run flags (without ``--controller``: the nominal law, the runtime's own cost)."""
    env = dict(os.environ, SWARM_RUN_MEASURE_PSS="1")
    if "--controller" not in flags:
        flags = ("--controller", "nominal", *flags)
    cmd = [sys.executable, *entry, "--robots", str(robots), "--faults", faults,
           "--clock", clock, "--steps", str(steps), "--out", str(out), "--quiet", "--startup-timeout", "60", *flags]
    t0 = time.monotonic()
    with tempfile.TemporaryFile("w+") as errors:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=errors, text=True,
                                start_new_session=True)
        try:
            per_pid = _cpu_per_step(out, proc, steps) if cpu and steps >= 3 * _SAVE_EVERY else None
            proc.wait(timeout=1800)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, 9)
                proc.wait()
        total = time.monotonic() - t0
        if proc.returncode != 0:
            errors.seek(0)
            raise RuntimeError(f"swarm-run failed ({proc.returncode}): {errors.read().strip().splitlines()[-1:]}")
    result = {"summary": json.loads((out / "summary.json").read_text()),
              "server": json.loads((out / "server.json").read_text()),
              "launch": json.loads((out / "launch.json").read_text()), "total_s": total}
    if per_pid is not None:
        result["cpu_per_step"] = cpu_by_role(out, per_pid)
    return result


def thread_cpu_ns(pid: int) -> int:
    """CPU nanoseconds run so far by the live threads of ``pid`` (``/proc/<pid>/task/*/schedstat``: finer than
    the clock ticks of ``/proc/<pid>/stat``)."""
    total = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            total += int((task / "schedstat").read_text().split()[0])
        except (OSError, ValueError, IndexError):  # a thread that ended meanwhile
            pass
    return total
