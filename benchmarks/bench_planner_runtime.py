"""Benchmark: receiver-local planning inside `swarm-run` against the nominal controller, same run.

Prints, interleaved repeats of each controller on the same machine (medians):
- realtime N = 16: real-time factor and share of late commands (targets RTF >= 1.0, late <= 1 %);
- lockstep N = 16: real-time multiple (target >= 2x);
- the planning robots' plan choice (one batch-25 ``Planner.choose`` per replan) p50 / p99 ms;
- the steady-state CPU of all robots per model step (lockstep; less sensitive to other load on the
  machine than the wall-clock figures): the planning cost is the difference.

The planner is a random agent + planner over ``PlanGrid``'s 25 plans (its arithmetic is a trained
one's: only the weights differ), exported as ``swarm-train planner`` does; ``--agent DIR`` flies
a trained one instead.

Usage: ``python benchmarks/bench_planner_runtime.py [--quick] [--repeats K] [--steps T] [--agent DIR]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from swarm_run_measure import run_swarm  # noqa: E402  (a sibling module, not a package)

ROBOTS = 16


def random_planner(folder: Path, seed: int = 0) -> Path:
    """``folder/planner.pt`` of a random agent + planner over PlanGrid's plans."""
    import torch

    from agents.agent import Agent
    from agents.config import AgentConfig
    from agents.planner import Planner
    from physics_server.branches import PlanGrid

    grid = PlanGrid()
    plans = torch.tensor(grid.alphas().reshape(grid.n_plans, -1), dtype=torch.float32)  # [25, 16]
    folder.mkdir(parents=True, exist_ok=True)
    Planner(Agent(AgentConfig(), seed=seed), plans, seed=seed).export(
        folder / "planner.pt", {"grid": grid.to_dict(), "replan_every": 4, "source": "bench random init"})
    return folder


def plan_ms(out: Path) -> list[float]:
    """Every planning robot's p50 and p99 plan-choice time of one run (robots/<i>.json)."""
    import json

    p50, p99 = [], []
    for path in sorted((out / "robots").glob("*.json")):
        timing = json.loads(path.read_text()).get("plan_ms")
        if timing:
            p50.append(timing["p50"])
            p99.append(timing["p99"])
    return [float(np.median(p50)), float(np.max(p99))] if p50 else [float("nan")] * 2


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="short runs, one repeat")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--steps", type=int, default=200, help="model steps per run (realtime: 0.1 s each)")
    p.add_argument("--agent", type=Path, default=None, help="a folder holding planner.pt (default: a random one)")
    p.add_argument("--world", default="v2", help="the world both controllers fly (a trained planner's: its own)")
    args = p.parse_args(argv)
    repeats, steps = (1, 40) if args.quick else (args.repeats, args.steps)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        folder = args.agent or random_planner(tmp / "planner")
        world = ("--world", args.world)
        controllers = {"nominal": ("--controller", "nominal", *world),
                       "cs-jepa": ("--controller", "cs-jepa", "--agent", str(folder), *world)}
        figures: dict[tuple[str, str], list] = {}
        for r in range(repeats):
            for clock in ("realtime", "lockstep"):
                for name, flags in controllers.items():  # interleaved: both see the same load
                    out = tmp / f"{clock}-{name}-{r}"
                    result = run_swarm(out, ROBOTS, clock, steps, flags=flags, cpu=clock == "lockstep")
                    s = result["summary"]
                    robots_cpu = result.get("cpu_per_step", {}).get("robots", float("nan"))
                    figures.setdefault((clock, name), []).append(
                        (s["real_time_factor"], s["late_command_share"] or 0.0, *plan_ms(out), robots_cpu))
    print(f"N = {ROBOTS}, {steps} model steps, --faults combined, {repeats} repeat(s) each, medians")
    for clock in ("realtime", "lockstep"):
        for name in controllers:
            rtf, late, p50, p99, robots_cpu = np.median(np.asarray(figures[(clock, name)], dtype=np.float64), axis=0)
            timing = "" if np.isnan(p50) else f"; plan choice p50 {p50:.2f} ms, p99 {p99:.2f} ms"
            if clock == "realtime":
                print(f"realtime {name:8s}: RTF {rtf:.3f} (target >= 1.0), late commands {100 * late:.2f} % "
                      f"(target <= 1 %){timing}")
            else:
                print(f"lockstep {name:8s}: {rtf:.2f}x real time (target >= 2x); robots' CPU "
                      f"{1e3 * robots_cpu:.1f} ms per model step (all {ROBOTS}){timing}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
