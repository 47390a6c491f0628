"""The benchmark scripts that have no other test run end to end on tiny sizes (figures not checked:
they are machine-dependent), print their summary lines and leave no process behind."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
import time
from pathlib import Path

import psutil

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _processes_running(script: Path) -> list[int]:
    found = []
    for proc in psutil.process_iter(["pid", "cmdline"]):
        if any(str(script) in part for part in proc.info["cmdline"] or ()):
            found.append(proc.info["pid"])
    return found


def test_bus_floor_runs_bare_and_real_and_cleans_up():
    script = BENCHMARKS / "bench_bus_floor.py"
    out = subprocess.run([sys.executable, str(script), "--robots", "4", "--degree", "2", "--steps", "10",
                          "--repeats", "1"], capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    for work in ("bare", "real"):
        line = re.search(rf"median +{work}: ([0-9.]+)x real time, ([0-9]+) ms of CPU", out.stdout)
        assert line is not None, out.stdout
        assert float(line.group(1)) > 0
    deadline = time.monotonic() + 10  # the forked robots exit right after the run's last line
    while _processes_running(script) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _processes_running(script) == []


def test_bus_floor_refuses_bad_flags():
    script = BENCHMARKS / "bench_bus_floor.py"
    out = subprocess.run([sys.executable, str(script), "--degree", "3"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "even --degree" in out.stderr


def test_cold_agent_step_prints_every_workload():
    out = subprocess.run([sys.executable, str(BENCHMARKS / "bench_cold_agent_step.py"), "--calls", "10"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    for name in ("agent step + prediction", "one torch op", "numpy sum of 4 MB", "pure-Python loop"):
        assert re.search(rf"{re.escape(name)}[^:]*: 0 ms [0-9]+ us \(1\.0x\)", out.stdout), out.stdout


def test_conditioned_step_prints_every_workload_against_the_plain_step():
    out = subprocess.run([sys.executable, str(BENCHMARKS / "bench_conditioned_step.py"), "--calls", "10"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert re.search(r"step \+ predict\s+[0-9]+\s+1\.00", out.stdout), out.stdout
    for name in ("value, 25 plans", "planner, 25 plans"):
        assert re.search(rf"{re.escape(name)}\s+[0-9]+\s+[0-9]+\.[0-9]{{2}}", out.stdout), out.stdout


def test_train_profile_sees_the_shard_gemms(capsys):
    # The share must come from ops the profiler really saw: profiling the shard threads' work from
    # the main thread once recorded nothing (a 0 % share that reads like a finding).
    spec = importlib.util.spec_from_file_location("bench_train", BENCHMARKS / "bench_train.py")
    bench_train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_train)
    from agents import AgentConfig
    from training.stage1 import Stage1Model

    model = Stage1Model(AgentConfig(), "future-recon", seed=0)
    windows = bench_train.synthetic_windows(4, 2, (17, 7), seed=0)
    share = bench_train.profile_steps(model, windows, 4, workers=2, steps=1)
    assert 0.05 < share < 0.95
    line = re.search(r"one 128-window shard on one thread: GEMM-family ops are ([0-9.]+)%", capsys.readouterr().out)
    assert line is not None and abs(float(line.group(1)) / 100 - share) < 1e-3
    assert all(p.grad is None for p in model.parameters())  # leaves the model as it found it


def test_branches_benchmark_prints_both_rates_and_their_ratio():
    out = subprocess.run([sys.executable, str(BENCHMARKS / "bench_branches.py"), "--quick"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    line = re.search(r"N=  8 .* ([0-9,]+) robot-steps/s; plain .* ([0-9,]+) robot-steps/s; ratio ([0-9.]+)", out.stdout)
    assert line is not None and float(line.group(3)) > 0, out.stdout
