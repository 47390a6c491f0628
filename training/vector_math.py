"""Make MKL's vector-math kernels bitwise repeatable: call each once, serially, before torch goes
multi-threaded.

Why: torch evaluates exp, tanh, log, sqrt, ... of contiguous float tensors with MKL's vector math
library (``ATen/cpu/vml.h``), in chunks of 2,048 elements spread over the intra-op threads (or, in
``training.data_parallel``, over the shard workers). MKL evidently sets each function up on its
first call: when two threads make that first call at once, one of them can compute it less
accurately, and a serial first call of the same function (not of another) prevents it. Measured on
the development VM (``results/benchmarks/first_call_determinism.txt``, ``python
benchmarks/check_first_call_determinism.py``): ``torch.exp`` of 3,840 float32 at two threads, as the
first exp of a fresh process, differed from the usual result in 8 of 100 processes, by up to 1.5e-4
relative (5.8e-8 otherwise); with this warm-up first, 0 of 100; after a serial call of another
function (log1p) instead, 6 of 100. The stage-1 targets (Gaussian anchor weights) are such an exp,
so about 1 sharded ``--threads 2`` training run in 30 was not bitwise repeatable.
"""
from __future__ import annotations

import functools

import torch

# Every op ATen routes through MKL VML (ATen/cpu/vml.h, IMPLEMENT_VML_MKL), plus the two it has
# routed there in other releases (expm1, log1p): a call costs microseconds, a missed one a flake.
_VML_OPS = ("acos", "asin", "atan", "cos", "erf", "erfc", "erfinv", "exp", "expm1", "log", "log10",
            "log1p", "log2", "sin", "sqrt", "tan", "tanh", "trunc")


@functools.cache
def warm_up_vector_math() -> tuple[str, ...]:
    """Call every MKL-backed elementwise op once, in this thread, on float32 and float64 inputs
    small enough to stay serial (< 2,048 elements). Call it from the main thread before any
    multi-threaded torch work; later calls return at once. Returns the ops it called."""
    for dtype in (torch.float32, torch.float64):
        x = torch.linspace(0.1, 0.9, 64, dtype=dtype)  # inside every op's domain
        with torch.no_grad():
            for name in _VML_OPS:
                getattr(torch, name)(x)
    return _VML_OPS


__all__ = ["warm_up_vector_math"]
