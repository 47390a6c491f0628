"""The GEMMs of a stage-1 training step alone: an upper bound on the step's ratio to the matmul peak.

`bench_train.py` measures a whole step (B = 256 windows, N = 10 and 18) against a dense 2048^3
matmul. This script asks how far the step's own matrix products could go if every other part of
it (gates, activations, losses, reductions, copies, Python) cost nothing:

1. one training step of one data-parallel shard (128 windows, one intra-op thread, the path that
   training runs at ``--threads 2``) and one forward-only model-selection batch (256 windows) are
   recorded under a ``TorchDispatchMode``: every GEMM-family call (mm, addmm, addmm_, bmm,
   baddbmm_, linear), with its shapes, strides and in-place / ``out=`` form;
2. only those calls are replayed, on buffers of the same shapes and strides: the training shard on
   two threads side by side (two shards, as training runs them), the selection batch on two
   intra-op threads, median over repeats, with the 2048^3 matmul measured alongside;
3. it prints the GEMMs' FLOPs (checked against ``FlopCounterMode``), their GFLOP/s, their ratio
   to the matmul peak, which no faster elementwise code can raise, and the projected 50-epoch
   paper run if the step were its GEMMs alone.

Usage: ``python benchmarks/bench_train_gemm_floor.py [--method cs-jepa|future-recon] [--repeats 7]``.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_train import (  # noqa: E402  (a sibling script, not a package)
    BATCH, EPOCHS, SELECTION_EPISODES_PER_SIZE, SIZES, TRAIN_EPISODES_PER_SIZE, WINDOWS_PER_EPISODE,
    matmul_gflops, step_flops, synthetic_windows)

from agents import AgentConfig  # noqa: E402
from training.data_parallel import ShardedBatches  # noqa: E402
from training.objectives import ObjectiveConfig  # noqa: E402
from training.stage1 import Stage1Model, batch_gradients, batch_losses  # noqa: E402

SHARDS = 2
_aten = torch.ops.aten
GEMM_OPS = {_aten.mm.default, _aten.mm.out, _aten.addmm.default, _aten.addmm.out, _aten.addmm_.default,
            _aten.bmm.default, _aten.bmm.out, _aten.baddbmm_.default, _aten.linear.default}


def _tensor_spec(t: torch.Tensor) -> tuple:
    return ("tensor", tuple(t.shape), tuple(t.stride()), t.dtype)


def _gemm_flops(func, args) -> int:
    """2 x multiply-adds of one recorded call, from the shapes of its operands."""
    shapes = [a[1] for a in args if isinstance(a, tuple) and a and a[0] == "tensor"]
    if func in (_aten.mm.default, _aten.mm.out):
        (m, k), (_, n) = shapes[0], shapes[1]
        return 2 * m * k * n
    if func in (_aten.addmm.default, _aten.addmm.out, _aten.addmm_.default):
        (m, k), (_, n) = shapes[1], shapes[2]
        return 2 * m * k * n
    if func in (_aten.bmm.default, _aten.bmm.out):
        (b, m, k), (_, _, n) = shapes[0], shapes[1]
        return 2 * b * m * k * n
    if func is _aten.baddbmm_.default:
        (b, m, k), (_, _, n) = shapes[1], shapes[2]
        return 2 * b * m * k * n
    if func is _aten.linear.default:
        inp, weight = shapes[0], shapes[1]
        return 2 * math.prod(inp[:-1]) * inp[-1] * weight[0]
    raise ValueError(f"not a GEMM: {func}")


class GemmRecorder(TorchDispatchMode):
    """Records every GEMM-family call as (op, argument specs, keyword specs); runs everything."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in GEMM_OPS:
            spec = lambda v: _tensor_spec(v) if isinstance(v, torch.Tensor) else v  # noqa: E731
            self.calls.append((func, tuple(spec(a) for a in args), {k: spec(v) for k, v in kwargs.items()}))
        return func(*args, **kwargs)


def record(model: Stage1Model, windows, n_robots: int, ids: np.ndarray, train: bool) -> list[tuple]:
    """The GEMM calls of one training step of the windows ``ids`` on one worker (``train``) or of
    one forward-only selection batch."""
    objective = ObjectiveConfig()
    recorder = GemmRecorder()
    if train:
        with ShardedBatches(1) as one, recorder:
            batch_gradients(model, windows, n_robots, ids, objective, one)
        model.zero_grad(set_to_none=True)
    else:
        with torch.no_grad(), recorder:
            batch_losses(model, windows, n_robots, ids, objective)
    return recorder.calls


class Replay:
    """The recorded calls on buffers of the same shapes and strides, allocated once: every call
    gets its own operands, so they are colder than in training, which reuses its buffers (the
    ``warm`` timing of ``run`` brackets this from the other side)."""

    def __init__(self, calls: list[tuple], seed: int) -> None:
        gen = torch.Generator().manual_seed(seed)
        buffers: dict[tuple, torch.Tensor] = {}

        def materialise(v, key):
            if not (isinstance(v, tuple) and v and v[0] == "tensor"):
                return v
            if (key, v) not in buffers:
                _, shape, stride, dtype = v
                t = torch.empty_strided(shape, stride, dtype=dtype)
                t.copy_(torch.randn(shape, generator=gen, dtype=dtype) * 0.1)  # no denormals, no NaN
                buffers[(key, v)] = t
            return buffers[(key, v)]

        self.calls = [(func, [materialise(a, (i, j)) for j, a in enumerate(args)],
                       {k: materialise(v, (i, k)) for k, v in kwargs.items()})
                      for i, (func, args, kwargs) in enumerate(calls)]
        self.flops = sum(_gemm_flops(func, args) for func, args, _ in calls)
        self.bytes = sum(t.untyped_storage().nbytes() for t in buffers.values())

    def run(self, warm: bool = False) -> float:
        """Run every call once; returns the seconds spent. ``warm``: run each call twice in a row
        and count only the second, whose operands the first has just brought into the caches."""
        if not warm:
            t0 = time.perf_counter()
            for func, args, kwargs in self.calls:
                func(*args, **kwargs)
            return time.perf_counter() - t0
        spent = 0.0
        for func, args, kwargs in self.calls:
            func(*args, **kwargs)
            t0 = time.perf_counter()
            func(*args, **kwargs)
            spent += time.perf_counter() - t0
        return spent


def _side_by_side(replays: list[Replay], warm: bool) -> float:
    """Seconds of running each replay on its own thread (one intra-op thread each), together: the
    wall time, or with ``warm`` the largest per-thread sum of second runs."""
    start = threading.Barrier(len(replays) + 1)
    done: list[tuple[float, float]] = []

    def worker(replay: Replay) -> None:
        torch.set_num_threads(1)
        start.wait()
        spent = replay.run(warm)
        done.append((time.perf_counter(), spent))

    threads = [threading.Thread(target=worker, args=(r,)) for r in replays]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    return max(spent for _, spent in done) if warm else max(end for end, _ in done) - t0


def main(argv: list[str] | None = None) -> int:
    """Record, replay, print."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--method", choices=("cs-jepa", "future-recon"), default="cs-jepa")
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error("need --repeats >= 1")
    torch.manual_seed(0)
    torch.set_num_threads(SHARDS)
    model = Stage1Model(AgentConfig(), args.method, seed=0)
    for param in model.agent.encoder.parameters():
        param.requires_grad_(False)
    target_dim = (17, 65) if args.method == "cs-jepa" else (17, 7)
    print(f"machine: {os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.1f}; {args.method}, "
          f"B={BATCH} as {SHARDS} shards of {BATCH // SHARDS} windows; median of {args.repeats}")
    train_batches = math.ceil(TRAIN_EPISODES_PER_SIZE * WINDOWS_PER_EPISODE / BATCH)
    eval_batches = math.ceil(SELECTION_EPISODES_PER_SIZE * WINDOWS_PER_EPISODE / BATCH)
    epoch_s, ratios = {False: 0.0, True: 0.0}, {False: [], True: []}
    for n in SIZES:
        windows = synthetic_windows(n, 4, target_dim, seed=n)
        ids = np.arange(BATCH) % windows.groups[n].n_windows
        torch.set_num_threads(1)  # a shard runs on one intra-op thread
        shard_calls = record(model, windows, n, ids[: BATCH // SHARDS], train=True)
        torch.set_num_threads(SHARDS)  # the selection pass: whole batches on the intra-op threads
        eval_calls = record(model, windows, n, ids, train=False)
        shards = [Replay(shard_calls, seed=s) for s in range(SHARDS)]
        selection = Replay(eval_calls, seed=SHARDS)
        counted = step_flops(model, windows, n, fused=True)
        flops = SHARDS * shards[0].flops
        print(f"N={n:>3}: {len(shard_calls)} GEMM calls per shard, {flops / 1e9:.2f} GFLOP per step "
              f"(FlopCounterMode on the fused step: {counted / 1e9:.2f}); operand buffers "
              f"{shards[0].bytes / 2**20:.0f} MiB per shard", flush=True)
        for warm in (False, True):
            times = {"step": [], "eval": [], "peak": []}
            for i in range(args.repeats + 1):
                peak = matmul_gflops(1)
                step_s = _side_by_side(shards, warm)
                eval_s = selection.run(warm)
                if i > 0:  # the first round is a warm-up
                    for key, value in (("step", step_s), ("eval", eval_s), ("peak", peak)):
                        times[key].append(value)
            step_s, eval_s, peak = (statistics.median(times[k]) for k in ("step", "eval", "peak"))
            achieved = flops / step_s / 1e9
            ratios[warm].append(achieved / peak)
            epoch_s[warm] += train_batches * step_s + eval_batches * eval_s
            print(f"       {'operands warm' if warm else 'as replayed  '}: GEMMs alone {step_s * 1e3:6.1f} ms per step "
                  f"-> {achieved:6.1f} GFLOP/s, matmul {peak:.1f} alongside -> ratio {achieved / peak:.2f}; "
                  f"selection batch {eval_s * 1e3:.1f} ms", flush=True)
    for warm in (False, True):
        label = "operands warm (each call run twice, the second timed)" if warm else "as replayed"
        print(f"GEMMs alone, {label}: ratio to the matmul peak {min(ratios[warm]):.2f}-{max(ratios[warm]):.2f} "
              f"(an upper bound for the whole step; target >= 0.60); a paper run of GEMMs alone "
              f"{epoch_s[warm]:.1f} s/epoch x {EPOCHS} = {epoch_s[warm] * EPOCHS / 60:.1f} min (target <= 15 min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
