"""Is a fresh process's first multi-threaded ``torch.exp`` bitwise repeatable? (training.vector_math)

Starts ``--processes`` fresh interpreters per condition, one after another. Each computes, as its
first exp, ``torch.exp`` of the same 3,840 float32 values (the size of one 40-frame, 6-robot
episode's Gaussian anchor weights, which ATen cuts into two 2,048-element chunks, one per thread)
at ``--threads`` intra-op threads, and prints the result's digest and its largest relative error
against float64 numpy. Conditions:

* ``cold``: nothing before it;
* ``warm``: ``training.vector_math.warm_up_vector_math()`` first (what training and evaluation do);
* ``other``: a serial call of another MKL function (log1p) first, the control.

Prints, per condition, how many processes differ from the most common digest and the largest
error. Run from the repository root: ``python benchmarks/check_first_call_determinism.py``.
"""
from __future__ import annotations

import argparse
import collections
import subprocess
import sys
from pathlib import Path

ELEMENTS = 3840
CONDITIONS = ("cold", "warm", "other")


def _values():
    import numpy as np

    return np.random.default_rng(0).uniform(-15.0, 0.0, ELEMENTS).astype(np.float32)  # exp args of anchor weights


def child(condition: str, threads: int) -> None:
    """One fresh process: the first exp, then its digest and error on stdout."""
    import hashlib

    import numpy as np
    import torch

    torch.set_num_threads(threads)
    if condition == "warm":
        from training.vector_math import warm_up_vector_math

        warm_up_vector_math()
    elif condition == "other":
        torch.log1p(torch.zeros(8))
    x = _values()
    with torch.no_grad():
        y = torch.exp(torch.from_numpy(x)).numpy()  # [3840], the process's first multi-threaded exp
    exact = np.exp(x.astype(np.float64))
    error = float(np.max(np.abs(y - exact) / exact))
    print(hashlib.sha256(y.tobytes()).hexdigest(), repr(error))


def main(processes: int, threads: int) -> int:
    root = Path(__file__).resolve().parent.parent
    print(f"{processes} fresh processes per condition, first torch.exp of {ELEMENTS} float32 at {threads} threads")
    for condition in CONDITIONS:
        digests, errors = [], []
        for _ in range(processes):
            out = subprocess.run([sys.executable, __file__, "--child", condition, "--threads", str(threads)],
                                 cwd=root, capture_output=True, text=True, check=True, timeout=120)
            digest, error = out.stdout.split()
            digests.append(digest)
            errors.append(float(error))
        modal, count = collections.Counter(digests).most_common(1)[0]
        modal_error = max(e for d, e in zip(digests, errors) if d == modal)
        print(f"{condition:>5}: {processes - count} of {processes} differ from the most common result; "
              f"largest relative error {max(errors):.2e} (most common result: {modal_error:.2e})")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--processes", type=int, default=100, help="fresh processes per condition (default 100)")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    parser.add_argument("--child", choices=CONDITIONS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.processes < 1 or args.threads < 2:
        parser.error("--processes must be >= 1 and --threads >= 2 (one thread has no race)")
    if args.child:
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
        child(args.child, args.threads)
        sys.exit(0)
    sys.exit(main(args.processes, args.threads))
