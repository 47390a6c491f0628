"""How fast lockstep `swarm-run` could go on this machine if the agent cost nothing.

Runs interleaved pairs of the same lockstep run (default N = 108, 100 steps, combined faults):
the real runtime, and the same runtime with the agent's arithmetic removed
(``agent_free_swarm_run.py``: ``Agent.step`` returns its input memory, ``predict_collective`` a
cached zero tensor; every message, wait and controller call stays). Prints, per run and as medians:
the real-time factor, the steady-state CPU per model step by role, and the agent's in-situ share of
the robots' CPU. The agent-free figure is an upper bound for any agent optimisation: if it is below
the target, no faster agent step can reach it with one process per robot on these cores.

Usage: ``python benchmarks/bench_runtime_bound.py [--robots 108] [--steps 100] [--pairs 3]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from swarm_run_measure import SWARM_RUN, run_swarm  # noqa: E402  (a sibling module, not a package)

AGENT_FREE = (str(Path(__file__).resolve().parent / "agent_free_swarm_run.py"),)
VARIANTS = {"with agent": SWARM_RUN, "agent-free": AGENT_FREE}


def _line(label: str, res: dict, robots: int) -> str:
    cpu = res.get("cpu_per_step") or {}
    total = 1e3 * sum(cpu.values())
    return (f"{label:>10}: {res['summary']['real_time_factor']:.2f}x real time; CPU per model step "
            f"{total:.0f} ms (robots {1e3 * cpu.get('robots', float('nan')):.0f} ms = "
            f"{1e3 * cpu.get('robots', float('nan')) / robots:.2f} ms each)")


def main(argv: list[str] | None = None) -> int:
    """Run the pairs and print the figures."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=108)
    p.add_argument("--steps", type=int, default=100, help="model steps per run (>= 30)")
    p.add_argument("--pairs", type=int, default=3)
    args = p.parse_args(argv)
    if args.steps < 30 or args.pairs < 1 or args.robots < 1:
        p.error("need --steps >= 30 (the CPU window skips 10 steps at each end), --pairs >= 1, --robots >= 1")
    print(f"machine: {os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.1f} at start; "
          f"lockstep N={args.robots}, {args.steps} steps, combined faults, {args.pairs} interleaved pairs")
    runs: dict[str, list[dict]] = {k: [] for k in VARIANTS}
    with tempfile.TemporaryDirectory() as tmp:
        for pair in range(args.pairs):
            for label, entry in VARIANTS.items():
                res = run_swarm(Path(tmp) / f"{pair}-{label.replace(' ', '_')}", args.robots, "lockstep",
                                args.steps, cpu=True, entry=entry)
                runs[label].append(res)
                print(f"pair {pair} {_line(label, res, args.robots)}", flush=True)
    speed = {k: float(np.median([r["summary"]["real_time_factor"] for r in v])) for k, v in runs.items()}
    robots_ms = {k: 1e3 * float(np.median([r["cpu_per_step"]["robots"] for r in v if "cpu_per_step" in r]))
                 for k, v in runs.items()}
    total_ms = {k: 1e3 * float(np.median([sum(r["cpu_per_step"].values()) for r in v if "cpu_per_step" in r]))
                for k, v in runs.items()}
    cores = os.cpu_count() or 1
    agent_share = 1.0 - robots_ms["agent-free"] / robots_ms["with agent"]
    print(f"medians: with agent {speed['with agent']:.2f}x ({total_ms['with agent']:.0f} ms CPU per step), "
          f"agent-free {speed['agent-free']:.2f}x ({total_ms['agent-free']:.0f} ms CPU per step, so {cores} cores "
          f"cannot exceed {cores * 100.0 / total_ms['agent-free']:.2f}x); agent-free / with agent "
          f"{speed['agent-free'] / speed['with agent']:.2f}")
    print(f"the agent step in situ: {100 * agent_share:.0f} % of the robots' CPU "
          f"({(robots_ms['with agent'] - robots_ms['agent-free']) / args.robots:.2f} ms per robot per model step)")
    for label, v in runs.items():
        lost = sum(r["summary"]["predictions"]["published"] - r["summary"]["predictions"]["recorded"] for r in v)
        if lost:
            print(f"WARNING: {label} runs lost {lost} predictions on the bus (less work done)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
