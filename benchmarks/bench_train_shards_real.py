"""Real-data A/B of the stage-1 training loop: two ways of running the same paper-preset run.

``bench_train.py`` times single steps on synthetic batches; this runs the real loop
(``train_stage1``: precompute, every train batch, the model-selection pass, checkpoints) for a
few epochs of the paper preset on a real dataset, alternating the two ways (A, B; then B, A; ...)
so the host's drift hits both alike, and prints every epoch's seconds, the last model-selection
loss and the ratio of the totals. The runs write into a temporary folder that is removed afterwards.

``--compare shards`` (default): A = one batch on T intra-op threads, B = T data-parallel shards.
``--compare precision``: A = float32 matmuls, B = ``matmul_precision=bfloat16`` (both on T shards;
``training.precision``).

Usage: python benchmarks/bench_train_shards_real.py --data runs/replication/data \\
           --stage0 results/replication/stage0/stage0.pt [--method cs-jepa] [--compare shards|precision] \\
           [--epochs 3] [--repeats 2] [--threads 2]
(the dataset: ``swarm-data --preset paper --out runs/replication/data --seed 0``; the stage-0
checkpoint: ``results/replication/stage0/stage0.pt`` or ``swarm-train stage0 --preset paper ...``)
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from training.config import preset
from training.data import open_dataset
from training.precision import bfloat16_matmuls_supported
from training.stage1 import train_stage1


def _ways(compare: str, threads: int) -> dict[str, tuple[int, str]]:
    """label -> (workers, matmul_precision) of way A then way B."""
    if compare == "shards":
        return {"one batch, intra-op": (1, "float32"), f"{threads} shards": (threads, "float32")}
    return {"float32": (threads, "float32"), "bfloat16 matmuls": (threads, "bfloat16")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--stage0", required=True)
    parser.add_argument("--method", choices=("cs-jepa", "future-recon"), default="cs-jepa")
    parser.add_argument("--compare", choices=("shards", "precision"), default="shards")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=2, help="pairs of runs")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    if args.epochs < 1 or args.repeats < 1 or args.threads < 1:
        parser.error("--epochs, --repeats and --threads must be >= 1")
    if args.compare == "shards" and args.threads < 2:
        parser.error("--compare shards needs --threads >= 2 (with one thread both ways are the same)")
    if args.compare == "precision" and not bfloat16_matmuls_supported():
        parser.error("--compare precision needs a CPU with bfloat16 matmuls (AVX512-BF16 or AMX)")
    torch.set_num_threads(args.threads)
    dataset = open_dataset(args.data)
    ways = _ways(args.compare, args.threads)
    totals = dict.fromkeys(ways, 0.0)
    with tempfile.TemporaryDirectory(prefix="bench_train_real_") as tmp:
        for rep in range(args.repeats):
            order = list(ways) if rep % 2 == 0 else list(ways)[::-1]
            for label in order:
                workers, precision = ways[label]
                cfg = preset("paper", "stage1").replace(method=args.method, seed=0, epochs=args.epochs,
                                                        matmul_precision=precision)
                out = Path(tmp) / f"rep{rep}_{list(ways).index(label)}"
                t0 = time.perf_counter()
                train_stage1(cfg, dataset, args.stage0, out, progress=False, workers=workers)
                seconds = time.perf_counter() - t0
                totals[label] += seconds
                log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
                print(f"{args.method} pair {rep} {label}: epoch seconds {[r['seconds'] for r in log]}, "
                      f"model-selection loss {log[-1]['selection_loss']:.5f}, run {seconds:.1f} s", flush=True)
    (a, a_s), (b, b_s) = totals.items()
    print(f"{args.method}, {args.repeats} x {args.epochs} epochs each way at {args.threads} threads: {a} {a_s:.1f} s, "
          f"{b} {b_s:.1f} s -> {b} {a_s / b_s:.2f}x faster")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
