"""Benchmark of counterfactual-branch generation against the plain episode simulator.

Prints, in one run, medians over interleaved repeats, per swarm size N:
1. ``simulate_branches`` of one episode (the paper preset's plan family and context frames): the
   wall time, branches per second and branch robot-steps per second (C x P x S x N per episode;
   the base episode's own time taken out, measured as ``simulate(n_episodes=1)`` in the same round);
2. ``simulate_episodes`` of as many episodes as there are plans, 200 frames: robot-steps per second;
3. the ratio of the two robot-step rates (both include labels: a branch frame is labelled as an
   episode frame is).

Usage: python benchmarks/bench_branches.py [--quick] [--repeats R] [--seed S]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import numpy as np

from physics_server.branches import simulate_branches
from physics_server.pointmass import simulate, simulate_episodes
from training.data.branch_config import paper


def bench_size(n: int, repeats: int, seed: int, steps: int | None, contexts: int) -> None:
    """Branch generation vs the plain simulator at swarm size n (flocking, small world)."""
    cfg = paper() if steps is None else dataclasses.replace(paper(), steps=steps)
    pm_cfg, family = cfg.pointmass(), cfg.family
    frames = cfg.context_frames(contexts)
    n_plans, horizon = family.n_plans, family.horizon

    def branches():
        simulate_branches(pm_cfg, task="flocking", n_robots=n, graph="small_world",
                          rng=np.random.default_rng(seed), context_frames=frames, family=family)

    def base():
        simulate(pm_cfg, task="flocking", n_robots=n, graph="small_world", n_episodes=1,
                 rng=np.random.default_rng(seed))

    def plain():
        simulate_episodes(pm_cfg, task="flocking", n_robots=n, graph="small_world",
                          rngs=[np.random.default_rng([seed, e]) for e in range(n_plans)])

    cases = {"branches": branches, "base": base, "plain": plain}
    wall: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(repeats):  # interleaved: load swings on a shared machine hit every case alike
        for name, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            wall[name].append(time.perf_counter() - t0)
    med = {name: float(np.median(times)) for name, times in wall.items()}
    n_branches = len(frames) * n_plans
    branch_only = max(med["branches"] - med["base"], 1e-9)
    branch_rate = n_branches * horizon * n / branch_only
    plain_rate = n_plans * pm_cfg.steps * n / med["plain"]
    print(f"  N={n:3d}  episode + {n_branches} branches {med['branches'] * 1e3:7.1f} ms "
          f"(base episode {med['base'] * 1e3:6.1f} ms): {n_branches / med['branches']:8,.0f} branches/s, "
          f"{n_branches / branch_only:8,.0f} branches/s of branch time, {branch_rate:11,.0f} robot-steps/s; "
          f"plain simulate_episodes(E={n_plans}) {plain_rate:11,.0f} robot-steps/s; ratio {branch_rate / plain_rate:.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one small size, 40-frame episodes, one repeat")
    parser.add_argument("--repeats", type=int, default=None, help="timing repeats (median)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    repeats = args.repeats or (1 if args.quick else 5)
    if repeats < 1:
        parser.error("--repeats must be >= 1")
    sizes, steps, contexts = ((8,), 40, 2) if args.quick else ((8, 16, 32), None, 6)
    cfg = paper()
    print(f"[branches] world {cfg.world}, {cfg.family.n_plans} plans of {cfg.family.horizon} steps, "
          f"{contexts} contexts per episode, flocking, small world, median of {repeats} (wall clock, "
          f"labels included; the machine may be shared)")
    for n in sizes:
        bench_size(n, repeats, args.seed, steps, contexts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
