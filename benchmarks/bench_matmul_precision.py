"""Matmul throughput in float32 and with bfloat16 inputs (``matmul_precision=bfloat16``) on this CPU.

Prints, each as a median over repeats with the two precisions alternating:
1. a dense 2048^3 matmul at --threads threads: float32, float32 tensors with bfloat16 inputs
   (``torch.backends.mkldnn.matmul.fp32_precision = "bf16"``, what ``training.precision`` sets),
   and native bfloat16 tensors;
2. the GEMM shapes of one stage-1 shard (B = 128 windows, N = 18; one intra-op thread, as a shard
   runs): the unroll's per-frame projections and weight gradients, the predictor's loss-chunk
   GEMMs (``training/fused_target_loss.py``), float32 against bfloat16 inputs.
Whether the CPU has native bfloat16 matmuls (AVX512-BF16 / AMX) is printed first; without them
``matmul_precision=bfloat16`` is refused by training.

Usage: python benchmarks/bench_matmul_precision.py [--repeats 30] [--threads 2]
"""
from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable

import torch

from training.precision import bfloat16_matmuls_supported, matmul_precision

# (name, M, K, N): out[M, N] = A[M, K] @ B[K, N] for one shard of 128 windows x 18 robots.
SHARD_SHAPES = (
    ("unroll input projection", 2304, 64, 192),
    ("unroll recurrent n-gate", 2304, 64, 64),
    ("unroll weight gradient", 192, 2304, 64),
    ("predictor readout", 3978, 128, 65),
    ("predictor previous-token input", 3978, 65, 128),
    ("readout weight gradient", 65, 3978, 128),
)


def _median_seconds(fn: Callable[[], object], repeats: int) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _gflops(m: int, k: int, n: int, seconds: float) -> float:
    return 2.0 * m * k * n / seconds / 1e9


def _alternate(fns: dict[str, Callable[[], object]], repeats: int, precisions: dict[str, str]) -> dict[str, float]:
    """Median seconds of each way, the ways alternating in rounds (the host drifts)."""
    samples: dict[str, list[float]] = {name: [] for name in fns}
    rounds = 3
    for _ in range(rounds):
        for name, fn in fns.items():
            with matmul_precision(precisions[name]):
                samples[name].append(_median_seconds(fn, max(1, repeats // rounds)))
    return {name: statistics.median(values) for name, values in samples.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    if args.repeats < 3 or args.threads < 1:
        parser.error("--repeats must be >= 3 and --threads >= 1")
    supported = bfloat16_matmuls_supported()
    print(f"native bfloat16 matmuls (AVX512-BF16 / AMX) through oneDNN: {'yes' if supported else 'no'}")
    if not supported:
        return 0
    generator = torch.Generator().manual_seed(0)
    torch.set_num_threads(args.threads)
    n = 2048
    a, b = torch.randn(n, n, generator=generator), torch.randn(n, n, generator=generator)
    a16, b16 = a.bfloat16(), b.bfloat16()
    big = _alternate({"float32": lambda: a @ b, "bfloat16 inputs": lambda: a @ b, "bfloat16 tensors": lambda: a16 @ b16},
                     args.repeats, {"float32": "float32", "bfloat16 inputs": "bfloat16", "bfloat16 tensors": "float32"})
    print(f"dense {n}^3 matmul at {args.threads} threads: " + ", ".join(
        f"{name} {_gflops(n, n, n, seconds):.0f} GFLOP/s" for name, seconds in big.items()))
    torch.set_num_threads(1)
    print("one shard's GEMM shapes at 1 thread (float32 -> bfloat16 inputs):")
    for name, m, k, width in SHARD_SHAPES:
        left, right = torch.randn(m, k, generator=generator), torch.randn(k, width, generator=generator)
        out = torch.empty(m, width)
        fn = lambda: torch.mm(left, right, out=out)  # noqa: E731
        way = _alternate({"float32": fn, "bfloat16": fn}, args.repeats, {"float32": "float32", "bfloat16": "bfloat16"})
        fp32, bf16 = _gflops(m, k, width, way["float32"]), _gflops(m, k, width, way["bfloat16"])
        print(f"  {name:32s} [{m} x {k}] @ [{k} x {width}]: {fp32:6.0f} -> {bf16:6.0f} GFLOP/s ({bf16 / fp32:.2f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
