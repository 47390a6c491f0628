"""What scoring plans costs a robot: the plain agent step against the action-conditioned calls.

Same process, same run, one torch thread (as in every robot process), batch 1 robot:
- ``step + predict``: ``Agent.step`` then ``predict_collective`` (what every robot does per model step);
- ``value, 25 plans``: ``ActionConditionedAgent.score_plans`` on the value study's 25 plans (one
  batch of 25: plan encoder, frozen predictor, ridge readout);
- ``planner, 25 plans``: ``Planner.choose`` on the closed-loop 5 x 5 grid (one batch of 25: plan
  encoder, predictor, plan head, argmax).
Each line is the median over ``--calls`` back-to-back calls and its ratio to the plain step.

Usage: ``python benchmarks/bench_conditioned_step.py [--calls 300]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from agents import ActionConditionedAgent, Agent  # noqa: E402
from agents.planner import Planner  # noqa: E402
from physics_server.branches import PlanFamily, PlanGrid  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_cold_agent_step import median_latency_us  # noqa: E402  (a sibling script, not a package)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=300, help="timed calls per workload")
    args = p.parse_args(argv)
    if args.calls < 10:
        p.error("need --calls >= 10")
    torch.set_num_threads(1)
    agent = Agent(seed=0).eval()
    value_plans = torch.tensor(PlanFamily().alphas(), dtype=torch.float32)  # [25, 4]
    grid = PlanGrid().alphas()
    grid_plans = torch.tensor(grid.reshape(len(grid), -1), dtype=torch.float32)  # [25, 16]
    conditioned = ActionConditionedAgent(agent, value_plans.shape[1], seed=0).eval()
    planner = Planner(agent, grid_plans, seed=0).eval()
    obs, nbar, h = torch.zeros(1, 1, agent.cfg.obs_dim), torch.zeros(1, 1, agent.cfg.memory), torch.randn(1, 1, agent.cfg.memory)

    def plain() -> None:
        with torch.inference_mode():
            agent.predict_collective(agent.step(obs, nbar, h))

    def value() -> None:
        with torch.inference_mode():
            conditioned.score_plans(h[0, 0], value_plans)

    def plan() -> None:
        with torch.inference_mode():
            planner.choose(h)

    base = median_latency_us(plain, 0.0, args.calls)
    print(f"{'workload':<22}{'median us':>12}{'x plain step':>14}")
    for name, fn in (("step + predict", plain), ("value, 25 plans", value), ("planner, 25 plans", plan)):
        t = base if fn is plain else median_latency_us(fn, 0.0, args.calls)
        print(f"{name:<22}{t:>12.0f}{t / base:>14.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
