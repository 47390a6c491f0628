"""How float32 matmuls run during stage-1 training steps: exactly, or on bfloat16 inputs.

``matmul_precision = "bfloat16"`` keeps every tensor, weight, optimiser state and elementwise op in
float32; only the matmul family (mm, addmm, bmm, ...) rounds its two inputs to bfloat16 (8-bit
mantissa) and accumulates in float32, through oneDNN. On CPUs with AMX (Intel Sapphire Rapids
and later) those GEMMs run 2-3x faster; whole stage-1 training runs, whose elementwise work is
unchanged, measured 1.10x (CS-JEPA) and 1.20x (Future-Recon) on the 2-core development VM
(``benchmarks/bench_train_shards_real.py --compare precision``). It is torch's
``torch.backends.mkldnn.matmul.fp32_precision = "bf16"``, applied only inside
:func:`matmul_precision` and restored afterwards, so precomputed targets, the model-selection
pass, evaluation and the deployed robots stay float32. A CPU without native bfloat16 matmuls is
refused: there the setting would change the numbers without the speed it exists for.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch

from training.config import ConfigError

# torch's names, for torch.backends.mkldnn.matmul.fp32_precision, of training.config.MATMUL_PRECISIONS.
_TORCH_SETTING = {"float32": "ieee", "bfloat16": "bf16"}


def bfloat16_matmuls_supported() -> bool:
    """Whether this CPU runs bfloat16 matmuls natively (AVX512-BF16 or AMX) through oneDNN."""
    return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def check_matmul_precision(name: str) -> None:
    """Refuse (one line) a precision this build or CPU cannot run as intended. ``name`` is one of
    ``MATMUL_PRECISIONS`` (``Stage1Config`` validates it)."""
    if name == "bfloat16" and not bfloat16_matmuls_supported():
        raise ConfigError("matmul_precision=bfloat16 needs a CPU with bfloat16 matmuls (AVX512-BF16 or AMX) "
                          "and a torch with oneDNN; this machine has none: use float32")


@contextmanager
def matmul_precision(name: str) -> Iterator[None]:
    """Within the block, float32 matmuls on CPU run at ``name`` ("float32": exact; "bfloat16":
    bfloat16 inputs, float32 accumulation). The process-wide setting (it holds for every thread,
    the data-parallel shards included) comes back afterwards."""
    check_matmul_precision(name)
    backend = torch.backends.mkldnn.matmul
    previous = backend.fp32_precision
    # "none" (torch's default) already means exact float32: leave it, so default runs stay
    # bitwise what they were before this setting existed.
    wanted = previous if name == "float32" and previous in ("none", "ieee") else _TORCH_SETTING[name]
    backend.fp32_precision = wanted
    try:
        yield
    finally:
        backend.fp32_precision = previous


__all__ = ["bfloat16_matmuls_supported", "check_matmul_precision", "matmul_precision"]
