"""Generate a counterfactual-branch dataset (``swarm-data branches``) and write it atomically.

Layout (docs/branches.md): DIR/manifest.json plus DIR/<split>/<k>-<task>-n<N>/<field>.npy, one
raw .npy file per field and episode: the episode's own fields (as in a swarm-data dataset, without
the episode axis) and its branches' fields (``branch_`` + the ``Branches`` field name). Raw .npy,
so the same config gives byte-identical files. The temporary folder, its publishing and the
removal of stale temporaries are those of swarm-data (training/data/destination.py).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from physics_server.branches import PlanFamily, PlanGrid
from training.data.branch_config import (BRANCH_SEED_DERIVATION, BRANCH_SPLITS, BranchDataConfig,
                                         BranchEpisodePlan)
from training.data.config import ConfigError
from training.data.destination import DestinationError, check_destination, publish, remove_stale_temporaries, \
    temporary_prefix
from training.data.identity import CONTENT_KEY, content_sha256
from training.data.manifest import EPISODE_FIELDS, MANIFEST_NAME
from training.data.writer import _jsonable, _provenance, _write_array, _write_bytes

BRANCH_FORMAT_NAME = "csjepa-branches"
BRANCH_FORMAT_VERSION = 1
BRANCH_PREFIX = "branch_"
# Fields of Branches on disk (name -> dtype, shape template); C contexts, P plans, S steps, for a
# sequence family (PlanFamily). A grid's alphas have an axis more (``branch_fields``).
BRANCH_FIELDS: dict[str, tuple[str, tuple[str | int, ...]]] = {
    "context_frames": ("int64", ("C",)),
    "alphas": ("float64", ("P", "S")),
    "positions": ("float32", ("C", "P", "S", "N", 2)),
    "velocities": ("float32", ("C", "P", "S", "N", 2)),
    "task_vectors": ("float32", ("C", "P", "S", "N", 2)),
    "active": ("bool", ("C", "P", "S", "N")),
    "adjacency": ("bool", ("C", "P", "S", "N", "N")),
    "labels": ("float32", ("C", "P", "S", 10)),
    "utility": ("float64", ("C", "P")),
    "score": ("float64", ("C", "P")),
}

GRID_ALPHAS = ("float64", ("P", "S", "A"))
"""Template of a PlanGrid's alphas: A = its axes (cohesion, cruise)."""


def branch_fields(family: PlanFamily | PlanGrid) -> dict[str, tuple[str, tuple[str | int, ...]]]:
    """BRANCH_FIELDS for ``family``: alphas [P, S] of a PlanFamily, [P, S, A] of a PlanGrid."""
    return BRANCH_FIELDS if isinstance(family, PlanFamily) else {**BRANCH_FIELDS, "alphas": GRID_ALPHAS}


def episode_files(plan: BranchEpisodePlan, cfg: BranchDataConfig) -> dict[str, tuple[str, list[int]]]:
    """Every file of one episode: relative path -> (dtype, shape), episode fields first."""
    sizes = {"T": cfg.n_steps, "N": plan.n_robots, "C": len(plan.context_frames),
             "P": cfg.family.n_plans, "S": cfg.family.horizon, "A": len(getattr(cfg.family, "AXES", ()))}
    files = {}
    for prefix, fields in (("", EPISODE_FIELDS), (BRANCH_PREFIX, branch_fields(cfg.family))):
        for name, (dtype, template) in fields.items():
            shape = [sizes[d] if isinstance(d, str) else d for d in template]
            files[f"{plan.split}/{plan.dirname}/{prefix}{name}.npy"] = (dtype, shape)
    return files


def split_records(cfg: BranchDataConfig) -> list[dict[str, Any]]:
    """The manifest's split records (episodes with their identity), rebuilt from the config alone."""
    records = []
    for name in BRANCH_SPLITS:
        spec = cfg.split(name)
        records.append({"name": name, "sizes": list(spec.sizes), "n_episodes": spec.episodes,
                        "contexts": spec.contexts,
                        "episodes": [{"index": p.index, "task": p.task, "n_robots": p.n_robots, "graph": p.graph,
                                      "seed": p.seed, "dir": p.dirname, "context_frames": list(p.context_frames)}
                                     for p in cfg.plan(name)]})
    return records


def branch_listed_files(manifest: Path) -> set[str] | None:
    """The files a branch manifest lists (what ``--force`` may replace), or None if it is not one."""
    try:
        data = json.loads(manifest.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != BRANCH_FORMAT_NAME:
        return None
    files = data.get("files")
    if not isinstance(files, dict):
        return set()
    own = {f"{name}.npy" for name in EPISODE_FIELDS} | {f"{BRANCH_PREFIX}{name}.npy" for name in BRANCH_FIELDS}
    return {rel for rel in files
            if len(parts := rel.split("/")) == 3 and parts[2] in own and not {"", ".", ".."} & set(parts)}


def check_branch_plan(cfg: BranchDataConfig) -> None:
    """Everything the writer checks before it simulates: the config, and that the simulator takes
    every (task, N, graph) of it (e.g. small_world needs N >= 5); ConfigError (one line)."""
    from physics_server.pointmass import simulate

    cfg.validate()
    tiny = dataclasses.replace(cfg.pointmass(), steps=2)
    for name in BRANCH_SPLITS:
        for task, n in sorted({(p.task, p.n_robots) for p in cfg.plan(name)}):
            try:
                simulate(tiny, task=task, n_robots=n, graph=cfg.graph, n_episodes=1, rng=np.random.default_rng(0))
            except ValueError as exc:
                raise ConfigError(f"{name}: the simulator rejects task={task}, N={n}, graph={cfg.graph}: {exc}") from None


def write_branch_dataset(cfg: BranchDataConfig, out: str | os.PathLike, *, force: bool = False,
                         progress: bool = False) -> dict[str, Any]:
    """Generate both splits of ``cfg`` into folder ``out`` atomically; return the manifest dict."""
    cfg = cfg.resolved()
    check_branch_plan(cfg)
    out = Path(os.path.abspath(out))
    if not out.name:
        raise DestinationError(f"output path {out} has no folder name; pick a folder like {out / 'branches'}")
    check_destination(out, force, branch_listed_files)  # fail fast, before simulating
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(out)
        tmp = Path(tempfile.mkdtemp(prefix=f"{temporary_prefix(out)}{os.getpid()}-", dir=out.parent))
    except OSError as exc:
        raise DestinationError(f"cannot create a folder in {out.parent}: {exc.strerror}") from None
    try:
        manifest = _generate_into(tmp, cfg, progress)
        publish(tmp, out, force, branch_listed_files)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _generate_into(tmp: Path, cfg: BranchDataConfig, progress: bool) -> dict[str, Any]:
    from physics_server.branches import simulate_branches
    from physics_server.collective import QUANTITY_NAMES

    pm_cfg = cfg.pointmass()
    plans = [p for name in BRANCH_SPLITS for p in cfg.plan(name)]
    files: dict[str, dict[str, Any]] = {}
    with tqdm(total=len(plans), desc="swarm-data branches", unit="ep", file=sys.stderr, disable=not progress,
              dynamic_ncols=True) as bar:
        for plan in plans:
            base, branches = simulate_branches(pm_cfg, task=plan.task, n_robots=plan.n_robots, graph=plan.graph,
                                               rng=np.random.default_rng(plan.seed),
                                               context_frames=list(plan.context_frames), family=cfg.family,
                                               context=cfg.context)
            arrays = {name: np.asarray(getattr(base, name))[0] for name in EPISODE_FIELDS}
            arrays.update({BRANCH_PREFIX + name: np.asarray(getattr(branches, name)) for name in BRANCH_FIELDS})
            folder = tmp / plan.split / plan.dirname
            folder.mkdir(parents=True)
            for rel, (dtype, shape) in episode_files(plan, cfg).items():
                array = arrays[Path(rel).stem]
                if str(array.dtype) != dtype or list(array.shape) != shape:
                    raise RuntimeError(f"simulate_branches broke its contract: {rel} is "
                                       f"{array.dtype}{list(array.shape)}, expected {dtype}{shape}")
                files[rel] = _write_array(tmp / rel, array)
            bar.update(1)
    manifest = {
        "format": BRANCH_FORMAT_NAME,
        "format_version": BRANCH_FORMAT_VERSION,
        "config": cfg.to_dict(),
        "world": cfg.world,
        "pointmass_config": _jsonable(dataclasses.asdict(pm_cfg)),
        "quantity_names": list(QUANTITY_NAMES),
        "provenance": _provenance(),
        CONTENT_KEY: None,  # filled in below, once the splits and files are known
        "fields": {"episode": {name: {"dtype": dt, "shape": list(shape)} for name, (dt, shape) in EPISODE_FIELDS.items()},
                   "branches": {BRANCH_PREFIX + name: {"dtype": dt, "shape": list(shape)}
                                for name, (dt, shape) in branch_fields(cfg.family).items()}},
        "seed_derivation": BRANCH_SEED_DERIVATION,
        "splits": split_records(cfg),
        "files": files,
    }
    manifest[CONTENT_KEY] = content_sha256(manifest)
    _write_bytes(tmp / MANIFEST_NAME, (json.dumps(manifest, indent=1, allow_nan=False) + "\n").encode("utf-8"))
    os.sync()  # everything on disk before the rename publishes it
    return manifest
