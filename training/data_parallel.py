"""Data-parallel batch gradients on one machine: a batch cut into shards, one worker thread each.

Why: a stage-1 step is many small GEMMs ([3.7k, 128] x [128, 65] per loss chunk, [4.6k, 64] x
[64, 192] per unroll frame). torch's intra-op threads split each of them across the cores, and on
the 2-core development VM the two-thread step was only ~1.6x the one-thread step. Here each worker
runs a whole contiguous shard of the batch on one intra-op thread (torch ops and the autograd
engine release the GIL), so the cores work on independent GEMMs side by side. Measured on that VM
(``results/benchmarks/bench_train_sharded.txt``): 2 shards against one batch on 2 intra-op threads
ran single steps 0.99-1.17x as fast (``benchmarks/bench_train.py``, both ways in the same run) and
real 3-epoch training runs 1.08-1.27x (``benchmarks/bench_train_shards_real.py``). Two shards side
by side each still take ~1.2x as long as one alone (shared cache and memory), so this is no 2x.
(Micro-batches of 64 or 128 windows inside a shard, against the ~110 MB of gate buffers that the
unroll of a 256-window batch of 18 robots keeps for its backward, measured no faster at one thread
or two and were dropped.)

Exactness: every shard's loss uses the normalisers of the whole batch
(``training.objectives.LossNormalisers``), so the shard losses sum to the batch loss and their
gradients to its gradient. Shards are contiguous slices of the batch, summed in shard order, so a
run is deterministic for a given worker count; other counts agree to float32 rounding, not bitwise.
One worker runs the batch in the calling thread on torch's own intra-op threads: the plain step.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence

import numpy as np
import torch

from training.vector_math import warm_up_vector_math

# The losses of some windows of a batch: window ids -> {"total": scalar tensor, other components}.
ShardLoss = Callable[[np.ndarray], dict[str, torch.Tensor]]


def _one_intra_op_thread() -> None:
    """Worker initialiser: this thread's torch ops run on it alone (OpenMP and MKL thread counts
    are per calling thread)."""
    torch.set_num_threads(1)


def _shard_gradients(shard_loss: ShardLoss, shard: np.ndarray, params: Sequence[torch.Tensor]):
    """(detached losses, gradient of every parameter or None) of one shard."""
    with torch.enable_grad():  # grad mode is per thread; a fresh worker has the default, be explicit
        losses = shard_loss(shard)
        grads = torch.autograd.grad(losses["total"], list(params), allow_unused=True)
    return {name: value.detach() for name, value in losses.items()}, grads


class ShardedBatches:
    """Batch gradients as ``workers`` shards side by side (see the module docstring). Use as a
    context manager, or call ``close``: the worker threads live until then."""

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers
        warm_up_vector_math()  # before workers make first calls side by side (training.vector_math)
        self._caller_threads = torch.get_num_threads()
        self._pool = (ThreadPoolExecutor(workers, thread_name_prefix="shard", initializer=_one_intra_op_thread)
                      if workers > 1 else None)

    def close(self) -> None:
        """Stop the workers; torch's global thread count goes back to the caller's."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
            # The workers' set_num_threads(1) also set the default that threads started later inherit.
            torch.set_num_threads(self._caller_threads)

    def __enter__(self) -> "ShardedBatches":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def shards(self, ids: np.ndarray) -> list[np.ndarray]:
        """Contiguous, non-empty slices of ``ids``, at most one per worker."""
        if len(ids) == 0:
            raise ValueError("an empty batch has no shards")
        return [part for part in np.array_split(ids, min(self.workers, len(ids))) if len(part)]

    def gradients(self, shard_loss: ShardLoss, ids: np.ndarray, params: Sequence[torch.nn.Parameter]) -> dict[str, float]:
        """Set every parameter's ``.grad`` to the gradient of the batch's total loss (None where no
        window reaches it); return the batch's loss components. ``shard_loss(part)`` must give the
        losses of windows ``part`` normalised as parts of the whole batch ``ids``."""
        def run(shard: np.ndarray):
            return _shard_gradients(shard_loss, shard, params)

        shards = self.shards(ids)
        if self._pool is None or len(shards) == 1:
            results = [run(shard) for shard in shards]
        else:
            results = [future.result() for future in [self._pool.submit(run, shard) for shard in shards]]
        for index, param in enumerate(params):
            grad = None
            for _, grads in results:  # shard order: deterministic sums
                if grads[index] is not None:
                    grad = grads[index] if grad is None else grad + grads[index]
            param.grad = grad
        total: dict[str, float] = {}
        for losses, _ in results:
            for name, value in losses.items():
                total[name] = total.get(name, 0.0) + float(value)
        return total


__all__ = ["ShardedBatches", "ShardLoss"]
