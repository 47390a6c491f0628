"""Stage-1 training throughput against the machine's dense float32 matmul peak (2 threads).

Prints, in one run:
1. dense float32 matmul throughput (torch 2048x2048 @ 2048x2048, median of repeats);
2. achieved FLOP/s of a full stage-1 training step (gather, unroll, predictor, heads, loss,
   backward, clip, Adam) on paper-sized batches (B = 256 windows, N = 10 and 18), synthetic inputs,
   run as training runs it: --threads data-parallel shards (training.data_parallel); with more
   than one thread the plain step (one batch on --threads intra-op threads) is timed alongside,
   interleaved, and the speed-up printed;
3. their ratio (target >= 0.60);
4. the projected wall time of one 50-epoch paper run: per epoch, ceil(60*181/256) = 43 training
   batches per swarm size (120 train episodes x 181 windows, half N = 10, half N = 18) plus the
   model-selection pass (30 episodes, forward only), plus the one-off precompute (target <= 15 min).

FLOPs are counted by torch.utils.flop_counter.FlopCounterMode over one real forward + backward
step of the model (matmul-family ops: mm, addmm, bmm, baddbmm; 2 FLOPs per multiply-add), both on
the plain autograd path (model FLOPs) and on the fused path that training runs (executed FLOPs);
the ratio uses the smaller count.
Elementwise work (GELU, gates, losses, Adam) is not counted, so the ratio is a lower bound on
matmul efficiency.

Usage: python benchmarks/bench_train.py [--method cs-jepa|future-recon] [--repeats 5] [--threads 2] [--profile]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np
import torch

from agents import AgentConfig
from training.objectives import ObjectiveConfig
from training.data_parallel import ShardedBatches
from training.stage1 import Stage1Model, batch_gradients, batch_losses
from training.windows import SizeGroup, WindowSet, row_normalised_adjacency, window_end_frames

BATCH = 256
SIZES = (10, 18)
EPOCHS = 50
TRAIN_EPISODES_PER_SIZE = 60  # 120 train episodes, half N = 10, half N = 18
SELECTION_EPISODES_PER_SIZE = 15
WINDOWS_PER_EPISODE = 181
FRAMES = 200


def matmul_gflops(repeats: int, n: int = 2048) -> float:
    """Median dense float32 matmul throughput in GFLOP/s."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, b)
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / statistics.median(times) / 1e9


def synthetic_windows(n_robots: int, n_episodes: int, target_dim: tuple[int, int], seed: int) -> WindowSet:
    """Random precomputed episodes shaped like the real ones (degree <= 4 graphs, all active)."""
    rng = np.random.default_rng(seed)
    adjacency = np.zeros((n_episodes, FRAMES, n_robots, n_robots), dtype=bool)  # [E, T, N, N]
    for k in (1, 2):  # ring-of-lattice neighbours +-1, +-2: degree 4
        idx = np.arange(n_robots)
        adjacency[..., idx, (idx + k) % n_robots] = True
        adjacency[..., (idx + k) % n_robots, idx] = True
    arrays = {
        "e": torch.from_numpy(rng.standard_normal((n_episodes, FRAMES, n_robots, 64), dtype=np.float32)),
        "active": torch.ones(n_episodes, FRAMES, n_robots, dtype=torch.bool),
        "adjacency": torch.from_numpy(row_normalised_adjacency(adjacency)),
        "target": torch.from_numpy(rng.standard_normal((n_episodes, FRAMES, *target_dim), dtype=np.float32)),
    }
    ends = window_end_frames(FRAMES)
    group = SizeGroup(n_robots, arrays, np.repeat(np.arange(n_episodes), len(ends)), np.tile(ends, n_episodes))
    return WindowSet({n_robots: group}, 16, (2, 4))


def step_flops(model: Stage1Model, windows: WindowSet, n_robots: int, *, fused: bool = False) -> float:
    """FLOPs of one training step (forward + backward), counted by torch's FlopCounterMode on the
    real model, so the count follows the architecture instead of a hand formula.

    ``fused=False`` counts the plain autograd path (per-frame unroll, unfused loss): the model's
    FLOPs. ``fused=True`` counts the GEMMs the fast path really executes; its in-place GEMMs
    (addmm_, baddbmm_) are mapped to their out-of-place formulas, which the counter lacks."""
    from torch.utils.flop_counter import FlopCounterMode

    def addmm_in_place(_self, mat1, mat2, *args, out_shape=None, **kwargs) -> int:  # shapes, not tensors
        return 2 * mat1[0] * mat1[1] * mat2[1]

    def baddbmm_in_place(_self, batch1, batch2, *args, out_shape=None, **kwargs) -> int:
        return 2 * batch1[0] * batch1[1] * batch1[2] * batch2[2]

    aten = torch.ops.aten
    ids = np.arange(BATCH) % windows.groups[n_robots].n_windows
    counter = FlopCounterMode(display=False, custom_mapping={aten.addmm_: addmm_in_place,
                                                            aten.baddbmm_: baddbmm_in_place})
    with counter:
        losses = batch_losses(model, windows, n_robots, ids, ObjectiveConfig(), fused=fused)
        losses["total"].backward()
    model.zero_grad(set_to_none=True)
    return float(counter.get_total_flops())


def time_steps(model: Stage1Model, windows: WindowSet, n_robots: int, repeats: int,
               workers: tuple[int, ...]) -> dict[int, dict[str, float]]:
    """For each worker count: median seconds of a full training step and of a forward-only
    (evaluation) batch, and the median matmul GFLOP/s measured right before each step (the machine
    is shared: interleaving makes the ratio compare step and peak under the same load). Worker
    counts are timed alternately on the same batches; 1 worker is the plain step on torch's
    intra-op threads."""
    objective = ObjectiveConfig()
    optimizer = torch.optim.Adam(model.trainable_parameters(), lr=5e-4, weight_decay=1e-7)
    rng = np.random.default_rng(0)
    runners = {w: ShardedBatches(w) for w in workers}
    times = {w: {"step": [], "eval": [], "peak": []} for w in workers}
    try:
        for i in range(repeats + 1):
            ids = rng.choice(windows.groups[n_robots].n_windows, size=BATCH, replace=False)
            order = workers if i % 2 == 0 else workers[::-1]
            for w in order:
                peak = matmul_gflops(1)
                t0 = time.perf_counter()
                batch_gradients(model, windows, n_robots, ids, objective, runners[w])
                torch.nn.utils.clip_grad_norm_(model.trainable_parameters(), 1.0)
                optimizer.step()
                t1 = time.perf_counter()
                with torch.no_grad():
                    batch_losses(model, windows, n_robots, ids, objective)
                t2 = time.perf_counter()
                if i > 0:  # first iteration is warm-up
                    times[w]["step"].append(t1 - t0)
                    times[w]["eval"].append(t2 - t1)
                    times[w]["peak"].append(peak)
    finally:
        for runner in runners.values():
            runner.close()
    return {w: {key: statistics.median(values) for key, values in t.items()} for w, t in times.items()}


GEMM_OPS = frozenset({"aten::mm", "aten::addmm", "aten::addmm_", "aten::bmm", "aten::baddbmm", "aten::baddbmm_"})


def profile_steps(model: Stage1Model, windows: WindowSet, n_robots: int, workers: int, steps: int = 2) -> float:
    """Profile ``steps`` warm training steps (gradients only; no matmul probe, no optimizer) of one
    shard as each of training's ``workers`` shard threads runs it: BATCH / workers windows on one
    intra-op thread (torch's profiler records only the thread that started it). Print the top ops
    and the GEMMs' share of the operators' self time, and return that share. The share bounds what
    any cut of the non-GEMM work can give: with every other op free, a step takes share x its time."""
    from torch.profiler import ProfilerActivity, profile

    objective = ObjectiveConfig()
    ids = np.arange(BATCH // workers) % windows.groups[n_robots].n_windows
    runner = ShardedBatches(1)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        batch_gradients(model, windows, n_robots, ids, objective, runner)  # warm-up: buffers, caches
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(steps):
                batch_gradients(model, windows, n_robots, ids, objective, runner)
    finally:
        torch.set_num_threads(threads)
        runner.close()
        model.zero_grad(set_to_none=True)
    averages = prof.key_averages()
    print(averages.table(sort_by="self_cpu_time_total", row_limit=15))
    total = sum(a.self_cpu_time_total for a in averages)
    gemm = sum(a.self_cpu_time_total for a in averages if a.key in GEMM_OPS)
    share = gemm / total if total > 0 else float("nan")
    print(f"N={n_robots}, one {len(ids)}-window shard on one thread: GEMM-family ops are {share:.1%} of the "
          f"operators' self time ({gemm / steps / 1e3:.1f} of {total / steps / 1e3:.1f} ms per step); with every "
          f"other op free a step would take {share:.2f}x its time")
    return share


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", choices=("cs-jepa", "future-recon"), default="cs-jepa")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--profile", action="store_true",
                        help="profile two N = 18 shard steps: top ops and the GEMMs' share of the time")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    load = os.getloadavg()[0]
    if load > (os.cpu_count() or 1):  # this script itself keeps ~1-2 cores busy
        # Other processes take cores away from the step but hardly from the one big matmul measured
        # alongside, so the ratio reads low (0.08 instead of 0.52 was seen under a test run).
        print(f"warning: load average {load:.1f} on {os.cpu_count()} cores; figures are only meaningful on an idle machine")
    torch.manual_seed(0)
    cfg = AgentConfig()
    target_dim = (17, 65) if args.method == "cs-jepa" else (17, 7)

    peak = matmul_gflops(max(args.repeats, 5))
    print(f"threads {args.threads}; dense fp32 matmul 2048^3: {peak:.1f} GFLOP/s (median of {max(args.repeats, 5)}; "
          f"re-measured before every timed step below)")
    model = Stage1Model(cfg, args.method, seed=0)
    for p in model.agent.encoder.parameters():
        p.requires_grad_(False)
    # Training runs a batch as --threads data-parallel shards (training.data_parallel); the plain
    # step on --threads intra-op threads is timed alongside as the baseline.
    workers = (args.threads, 1) if args.threads > 1 else (1,)
    epoch_s = 0.0
    total_flops, total_time, baseline_time, peaks = 0.0, 0.0, 0.0, []
    for n in SIZES:
        windows = synthetic_windows(n, 4, target_dim, seed=n)
        timing = time_steps(model, windows, n, args.repeats, workers)
        trained = timing[workers[0]]  # the way training runs the step
        step_s, eval_s, local_peak = trained["step"], trained["eval"], trained["peak"]
        peaks.append(local_peak)
        # The smaller of the model FLOPs and the FLOPs the fused path executes (it averages h
        # before projecting it, 64 instead of 192 columns), so the ratio never flatters the step.
        model_flops, executed_flops = step_flops(model, windows, n), step_flops(model, windows, n, fused=True)
        flops = min(model_flops, executed_flops)
        total_flops, total_time = total_flops + flops, total_time + step_s
        baseline_time += timing[1]["step"]
        train_batches = math.ceil(TRAIN_EPISODES_PER_SIZE * WINDOWS_PER_EPISODE / BATCH)
        eval_batches = math.ceil(SELECTION_EPISODES_PER_SIZE * WINDOWS_PER_EPISODE / BATCH)
        epoch_s += train_batches * step_s + eval_batches * eval_s
        print(f"N={n:>3} B={BATCH}: step {step_s * 1e3:7.1f} ms (fwd-only {eval_s * 1e3:6.1f} ms), "
              f"{flops / 1e9:6.2f} GFLOP/step (model {model_flops / 1e9:.2f}, executed {executed_flops / 1e9:.2f}) "
              f"-> {flops / step_s / 1e9:6.1f} GFLOP/s "
              f"(matmul {local_peak:.1f} GFLOP/s alongside -> ratio {flops / step_s / 1e9 / local_peak:.2f})")
        if args.threads > 1:
            plain = timing[1]
            print(f"       baseline, one batch on {args.threads} intra-op threads: step {plain['step'] * 1e3:7.1f} ms "
                  f"(fwd-only {plain['eval'] * 1e3:6.1f} ms) -> ratio {flops / plain['step'] / 1e9 / plain['peak']:.2f}; "
                  f"{args.threads} shards are {plain['step'] / step_s:.2f}x faster")
        if args.profile and n == max(SIZES):
            profile_steps(model, windows, n, workers[0])
    achieved = total_flops / total_time / 1e9
    peak_alongside = statistics.median(peaks)
    print(f"stage-1 {args.method} step, both sizes: {achieved:.1f} GFLOP/s achieved; "
          f"ratio to matmul measured alongside {achieved / peak_alongside:.2f} (target >= 0.60)")
    if args.threads > 1:
        print(f"{args.threads} data-parallel shards vs one batch on {args.threads} intra-op threads, both sizes: "
              f"{baseline_time / total_time:.2f}x faster")
    print(f"projected paper run: {epoch_s:.1f} s/epoch x {EPOCHS} epochs = {epoch_s * EPOCHS / 60:.1f} min "
          f"(target <= 15 min; excludes the one-off precompute, seconds)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
