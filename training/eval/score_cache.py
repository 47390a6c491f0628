"""The per-run score cache of ``swarm-eval``: ``OUT/cache/<run>.npz``, keyed by what changes the scores.

A run's scores (``training.eval.pipeline.RunScores``) depend on its checkpoint, the dataset, the
score-relevant eval config and the fixed quantity scales; the key is a sha256 over exactly these,
so a rerun with other statistics settings reuses the cache and any other change recomputes it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from swarm_common.atomic import atomic_write
from swarm_common.one_line import first_line
from training.eval.pipeline import FEATURE_KINDS, EvalConfig, RunScores

CACHE_FORMAT = 1


def cache_key(checkpoint_sha256: str, manifest_sha256: str, cfg: EvalConfig, scales) -> str:
    """sha256 over the run checkpoint, the dataset manifest, the score-relevant eval config and the
    fixed quantity scales s_d the endpoints divide by (scores of other scales are other numbers)."""
    blob = json.dumps({"format": CACHE_FORMAT, "checkpoint": checkpoint_sha256, "manifest": manifest_sha256,
                       "eval": cfg.run_cache_key(), "scales": [float(s) for s in np.ravel(scales)]},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def save_scores(path: Path, key: str, scores: RunScores) -> None:
    """Write ``scores`` to ``path`` (npz) atomically, tagged with its cache ``key``."""
    arrays: dict[str, np.ndarray] = {"key": np.array(key)}
    for family in scores.acc:
        arrays[f"acc/{family}"] = scores.acc[family]
        arrays[f"agr/{family}"] = scores.agr[family]
        arrays[f"tasks/{family}"] = np.array(scores.tasks[family])
    for kind, alphas in (scores.alphas or {}).items():
        arrays[f"alphas/{kind}"] = alphas
    atomic_write(path, lambda handle: np.savez_compressed(handle, **arrays))


def load_scores(path: Path, key: str, families: Sequence[str],
                on_damaged: Callable[[str], None] | None = None) -> RunScores | None:
    """Cached scores at ``path`` if present, readable and made under the same ``key``; else None.

    A file that exists but cannot be read as a score cache (truncated, overwritten, wrong arrays)
    is reported through ``on_damaged`` (one line) and treated as absent, so it is recomputed."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key:
                return None  # stale (other checkpoint, dataset or config): silently recomputed
            scores = RunScores(
                tasks={f: [str(t) for t in data[f"tasks/{f}"]] for f in families},
                acc={f: data[f"acc/{f}"] for f in families},
                agr={f: data[f"agr/{f}"] for f in families},
                alphas={k: data[f"alphas/{k}"] for k in FEATURE_KINDS if f"alphas/{k}" in data.files} or None,
            )
        for f in families:  # [E, F, K, Dr, Q], one task per episode
            shape = scores.acc[f].shape
            if (len(shape) != 5 or shape[0] != len(scores.tasks[f]) or shape[1] != len(FEATURE_KINDS)
                    or scores.agr[f].shape != shape):
                raise ValueError(f"{f} scores have shape {list(shape)}")
        return scores
    except Exception as exc:  # zipfile, zlib, npy and key errors alike: a cache entry is disposable
        if on_damaged is not None:
            on_damaged(f"{path} is damaged ({type(exc).__name__}: {first_line(exc, limit=120)}); recomputing it")
        return None
