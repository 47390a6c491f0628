"""What one agent step costs when its process has just woken up, against back-to-back calls.

A robot process runs one agent step (+ prediction) per 0.1 s model step and sleeps in between, so
every call starts with cold caches and TLBs: whatever the VM's host or the other processes ran
meanwhile has evicted the agent's code and data. This script measures that in one process on an
otherwise idle machine: the median CPU-visible latency of ``Agent.step`` + ``predict_collective``
(batch 1, one thread, as in ``swarm_runtime.robot``) called back to back, and after sleeping 0.5,
2, 10 and 50 ms before each call; next to it, the same for a single small torch op, a 4 MB numpy
reduction (data only) and a pure-Python loop (tiny code and data). It explains why a robot's agent
step costs several times the tight-loop figure inside `swarm-run` (``docs/runtime.md``).

Usage: ``python benchmarks/bench_cold_agent_step.py [--calls 200]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from agents.agent import Agent  # noqa: E402

GAPS_MS = (0.0, 0.5, 2.0, 10.0, 50.0)


def median_latency_us(fn, gap_ms: float, calls: int) -> float:
    """Median wall time of ``fn()`` in microseconds, sleeping ``gap_ms`` before each call."""
    for _ in range(50):  # warm: first calls pay lazy initialisation
        fn()
    times = []
    for _ in range(calls):
        if gap_ms:
            time.sleep(gap_ms / 1e3)
        t0 = time.perf_counter_ns()
        fn()
        times.append(time.perf_counter_ns() - t0)
    return float(np.median(times)) / 1e3


def main(argv: list[str] | None = None) -> int:
    """Print one line per workload: the median latency at every gap and its ratio to back to back."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=200, help="timed calls per gap")
    args = p.parse_args(argv)
    if args.calls < 10:
        p.error("need --calls >= 10")
    torch.set_num_threads(1)  # as in every robot process
    agent = Agent(seed=0).eval()
    obs, nbar, h = torch.zeros(1, 1, 10), torch.zeros(1, 1, 64), torch.zeros(1, 1, 64)  # [1, 1, ...]
    tokens = torch.randn(17, 128)  # [17, 128]: one predictor activation
    data = np.zeros(4_000_000 // 8)  # 4 MB

    def agent_step() -> None:
        with torch.inference_mode():
            agent.predict_collective(agent.step(obs, nbar, h))  # [1, 1, 2, 17, 65]

    def one_op() -> None:
        with torch.inference_mode():
            torch.relu(tokens)

    def python_loop() -> int:
        total = 0
        for i in range(3000):
            total += i * i
        return total

    workloads = {"agent step + prediction": agent_step, "one torch op (relu 17x128)": one_op,
                 "numpy sum of 4 MB": lambda: data.sum(), "pure-Python loop": python_loop}
    print(f"machine: {os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.1f}; torch "
          f"{torch.__version__}, 1 thread; median of {args.calls} calls after sleeping "
          f"{', '.join(f'{g:g}' for g in GAPS_MS)} ms")
    for name, fn in workloads.items():
        medians = [median_latency_us(fn, gap, args.calls) for gap in GAPS_MS]
        cells = ", ".join(f"{g:g} ms {m:.0f} us ({m / medians[0]:.1f}x)" for g, m in zip(GAPS_MS, medians))
        print(f"{name:>27}: {cells}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
