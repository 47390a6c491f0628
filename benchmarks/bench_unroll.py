"""Micro-benchmark of the stage-1 training unroll: fused whole-window GRU vs the per-frame reference.

Forward + backward of ``unroll_window_embedded`` alone (frozen e, loss ``h.square().sum()``,
gradients for the four GRU parameters) at B = 256 windows, T = 16 frames, N = 18 and 10 robots,
on one thread. Prints medians over repeats (new and reference interleaved in the same run) and the
speed-up ratio reference / new. Also times the no-grad forward (evaluation / prediction path).

Usage: python benchmarks/bench_unroll.py [--repeats 7] [--batch 256] [--steps 16] [--threads 1]
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from agents import Agent
from agents.memory import normalized_adjacency
from agents.unroll import unroll_window_embedded, unroll_window_embedded_reference


def _inputs(batch: int, steps: int, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Synthetic frozen e[B,T,N,64], active[B,T,N] (~10 % dropped) and row-normalised adjacency."""
    g = torch.Generator().manual_seed(seed)
    e = torch.randn(batch, steps, n, 64, generator=g)  # [B, T, N, 64]
    active = torch.rand(batch, steps, n, generator=g) > 0.1  # [B, T, N]
    upper = torch.triu(torch.rand(batch, steps, n, n, generator=g) < 0.3, diagonal=1)
    adj = (upper | upper.transpose(-1, -2)) & active[..., :, None] & active[..., None, :]  # [B, T, N, N]
    return e, active, normalized_adjacency(adj)


def _time_train_step(unroll, agent: Agent, e, active, adj) -> float:
    params = list(agent.memory.parameters())
    start = time.perf_counter()
    h = unroll(agent, e, active, adj)  # [B, N, 64]
    torch.autograd.grad(h.square().sum(), params)
    return (time.perf_counter() - start) * 1e3


def _time_no_grad(unroll, agent: Agent, e, active, adj) -> float:
    start = time.perf_counter()
    with torch.no_grad():
        unroll(agent, e, active, adj)
    return (time.perf_counter() - start) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=16)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.repeats < 1 or args.batch < 1 or args.steps < 1 or args.threads < 1:
        parser.error("--repeats, --batch, --steps and --threads must be positive")
    torch.set_num_threads(args.threads)
    agent = Agent(seed=0)
    print(f"B={args.batch} T={args.steps} threads={args.threads} repeats={args.repeats} (median ms)")
    for n in (18, 10):
        e, active, adj = _inputs(args.batch, args.steps, n, seed=n)
        for label, timer in (("fwd+bwd", _time_train_step), ("no-grad fwd", _time_no_grad)):
            timer(unroll_window_embedded, agent, e, active, adj)  # warm-up (allocator, BLAS init)
            timer(unroll_window_embedded_reference, agent, e, active, adj)
            new, ref = [], []
            for _ in range(args.repeats):  # interleaved so background load hits both alike
                new.append(timer(unroll_window_embedded, agent, e, active, adj))
                ref.append(timer(unroll_window_embedded_reference, agent, e, active, adj))
            new_ms, ref_ms = statistics.median(new), statistics.median(ref)
            print(f"N={n:3d} {label:12s} new {new_ms:8.1f} ms  reference {ref_ms:8.1f} ms  "
                  f"ratio {ref_ms / new_ms:5.2f}x")


if __name__ == "__main__":
    main()
