"""Real-data A/B of the stage-1 training loop: one batch on T intra-op threads vs T data-parallel shards.

``bench_train.py`` times single steps on synthetic batches; this runs the real loop
(``train_stage1``: precompute, every train batch, the model-selection pass, checkpoints) for a
few epochs of the paper preset on a real dataset, alternating the two ways (1 worker, T workers;
then T, 1; ...) so the host's drift hits both alike, and prints every epoch's seconds and the
ratio of the totals. The runs write into a temporary folder that is removed afterwards.

Usage: python benchmarks/bench_train_shards_real.py --data runs/replication/data \\
           --stage0 runs/replication/stage0/stage0.pt [--method cs-jepa] [--epochs 3] [--repeats 2] [--threads 2]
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
from training.stage1 import train_stage1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--stage0", required=True)
    parser.add_argument("--method", choices=("cs-jepa", "future-recon"), default="cs-jepa")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=2, help="pairs of runs")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    if args.threads < 2 or args.epochs < 1 or args.repeats < 1:
        parser.error("--threads must be >= 2 (with one thread both ways are the same), --epochs and --repeats >= 1")
    torch.set_num_threads(args.threads)
    dataset = open_dataset(args.data)
    cfg = preset("paper", "stage1").replace(method=args.method, seed=0, epochs=args.epochs)
    totals: dict[int, float] = {1: 0.0, args.threads: 0.0}
    with tempfile.TemporaryDirectory(prefix="bench_shards_") as tmp:
        for rep in range(args.repeats):
            order = (1, args.threads) if rep % 2 == 0 else (args.threads, 1)
            for workers in order:
                out = Path(tmp) / f"rep{rep}_workers{workers}"
                t0 = time.perf_counter()
                train_stage1(cfg, dataset, args.stage0, out, progress=False, workers=workers)
                seconds = time.perf_counter() - t0
                totals[workers] += seconds
                epochs = [json.loads(line)["seconds"] for line in (out / "log.jsonl").read_text().splitlines()]
                label = "one batch, intra-op" if workers == 1 else f"{workers} shards"
                print(f"{args.method} pair {rep} workers {workers} ({label}): epoch seconds {epochs}, "
                      f"run {seconds:.1f} s", flush=True)
    print(f"{args.method}, {args.repeats} x {args.epochs} epochs each way at {args.threads} threads: one batch "
          f"{totals[1]:.1f} s, {args.threads} shards {totals[args.threads]:.1f} s -> shards "
          f"{totals[1] / totals[args.threads]:.2f}x faster")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
