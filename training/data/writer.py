"""Generate a dataset family with the point-mass simulator and write it atomically.

Layout (docs/data_format.md): DIR/manifest.json plus DIR/<split>/<task>-n<N>/<field>.npy, one raw
.npy file per EpisodeBatch field and (split, task, N) group, episode axis first. Raw .npy (not
.npz) because a zip archive embeds timestamps: the same config must give byte-identical files.

Atomicity: everything is written into a fresh sibling folder DIR.tmp-HOST-PID-XXXX which is renamed
onto DIR only once complete and synced to disk. Any exception (KeyboardInterrupt included) removes
the temporary folder; one left by a SIGKILL is removed by the next write to DIR once its writer
(HOST, PID) is no longer running. An existing DIR is untouched until the new one is complete, and
replaced only with force=True, and only if it is empty or holds nothing but a dataset's own files
(manifest.json and the group files it lists), so --force never deletes anything else.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm import tqdm

from swarm_common.strict_keys import checked_fields
from training.data.config import ConfigError, DataConfig
from training.data.destination import (  # noqa: F401  (DestinationError, check_destination: public here too)
    DestinationError,
    check_destination,
    publish,
    remove_stale_temporaries,
    temporary_prefix,
)
from training.data.identity import CONTENT_KEY, content_sha256
from training.data.manifest import (
    EPISODE_FIELDS,
    FORMAT_NAME,
    FORMAT_VERSION,
    MANIFEST_NAME,
    SEED_DERIVATION,
    PlannedGroup,
    field_shape,
    file_path,
    plan_splits,
    split_record,
)

# simulate(cfg, *, task, n_robots, graph, n_episodes, rng) -> EpisodeBatch (docs/contracts.md)
SimulateFn = Callable[..., Any]


def resolve_pointmass_config(cfg: DataConfig) -> Any:
    """The PointMassConfig for `cfg`: its world's, then steps / process noise, then cfg.pointmass.

    Unknown override names or values of the wrong type are a ConfigError (one line).
    """
    from physics_server.pointmass import PointMassConfig
    from physics_server.worlds import get_world

    known = {f.name: f for f in dataclasses.fields(PointMassConfig)}
    default = get_world(cfg.world).pointmass
    overrides: dict[str, Any] = {"steps": cfg.steps, _noise_field(known): float(cfg.process_noise)}
    for key, value in checked_fields(PointMassConfig, cfg.pointmass, error=ConfigError).items():
        overrides[key] = _coerce_like(key, value, getattr(default, key))
    try:
        return dataclasses.replace(default, **overrides)
    except (TypeError, ValueError) as exc:  # the simulator's own validation of a bad value
        raise ConfigError(f"invalid PointMassConfig override: {exc}") from None


def _noise_field(known: dict[str, Any]) -> str:
    # The contract names T = cfg.steps; the process-noise field name is the simulator's choice.
    for name in ("process_noise", "noise", "process_noise_std", "noise_std"):
        if name in known:
            return name
    raise ConfigError("PointMassConfig has no process-noise field; cannot apply process_noise")


def _coerce_like(key: str, value: Any, default: Any) -> Any:
    """Coerce a parsed override to the type of the field's default (int -> float, list -> tuple)."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"PointMassConfig field {key!r} wants true/false, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"PointMassConfig field {key!r} wants a number, got {value!r}")
        return float(value)
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"PointMassConfig field {key!r} wants an integer, got {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"PointMassConfig field {key!r} wants a list, got {value!r}")
        return tuple(value)
    if default is not None and not isinstance(value, type(default)):
        raise ConfigError(f"PointMassConfig field {key!r} wants {type(default).__name__}, got {value!r}")
    return value


def check_registries(cfg: DataConfig) -> None:
    """ConfigError (one line) if a task or graph name is unknown to physics_server."""
    from physics_server.graphs import GRAPHS
    from physics_server.tasks import TASKS

    for task in cfg.tasks:
        if task not in TASKS:
            raise ConfigError(f"unknown task {task!r} (known: {', '.join(TASKS)})")
    for spec in cfg.splits:
        if spec.graph not in GRAPHS:
            raise ConfigError(f"split {spec.name}: unknown graph {spec.graph!r} (known: {', '.join(GRAPHS)})")


def write_dataset(
    cfg: DataConfig,
    out: str | os.PathLike,
    *,
    force: bool = False,
    progress: bool = True,
    simulate: SimulateFn | None = None,
) -> dict[str, Any]:
    """Generate every split of `cfg` into folder `out` atomically; return the manifest dict.

    `simulate` defaults to physics_server.pointmass.simulate (injectable for tests). Each
    episode is simulated with its own Generator from its planned seed, so an episode does not
    depend on which others are generated or in what order.
    """
    cfg.validate()
    out = Path(os.path.abspath(out))  # "." or "a/.." must have a real name and parent
    if not out.name:
        raise DestinationError(f"output path {out} has no folder name; pick a folder like {out / 'data'}")
    check_destination(out, force)  # fail fast, before spending time simulating
    simulate_batch = None
    if simulate is None:
        # One call per (split, task, N) group with one Generator per episode: rows are bit-identical
        # to per-episode calls (tested in physics_server) and ~3x cheaper.
        from physics_server.pointmass import simulate, simulate_episodes as simulate_batch
    pm_cfg, plan = check_plan(cfg, simulate)

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(out)  # what a SIGKILLed earlier write to `out` left behind
        tmp = Path(tempfile.mkdtemp(prefix=f"{temporary_prefix(out)}{os.getpid()}-", dir=out.parent))
    except OSError as exc:
        raise DestinationError(f"cannot create a folder in {out.parent}: {exc.strerror}") from None
    try:
        manifest = _generate_into(tmp, cfg, pm_cfg, plan, simulate, progress, simulate_batch)
        publish(tmp, out, force)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def check_plan(cfg: DataConfig, simulate: SimulateFn | None = None) -> tuple[Any, dict[str, list[PlannedGroup]]]:
    """Everything ``write_dataset`` checks before it simulates, the destination aside (so
    ``--dry-run`` refuses what a real run would): fields, task and graph names, point-mass
    overrides and the simulator's own limits. Returns the point-mass config and the plan."""
    cfg.validate()
    check_registries(cfg)
    pm_cfg = resolve_pointmass_config(cfg)
    if simulate is None:
        from physics_server.pointmass import simulate
    plan = plan_splits(cfg)
    _preflight(pm_cfg, plan, simulate)
    return pm_cfg, plan


def _preflight(pm_cfg: Any, plan: dict[str, list[PlannedGroup]], simulate: SimulateFn) -> None:
    """Let the simulator reject a (task, N, graph) combination before any real work (~0.1 s).

    E.g. small_world needs N >= 5: better one line now than a failure after minutes of generation.
    """
    tiny = dataclasses.replace(pm_cfg, steps=2)
    seen: set[tuple[str, int, str]] = set()
    for groups in plan.values():
        for g in groups:
            if (g.task, g.n_robots, g.graph) in seen:
                continue
            seen.add((g.task, g.n_robots, g.graph))
            try:
                simulate(tiny, task=g.task, n_robots=g.n_robots, graph=g.graph, n_episodes=1,
                         rng=np.random.default_rng(0))
            except ValueError as exc:
                raise ConfigError(f"split {g.split}: the simulator rejects task={g.task}, N={g.n_robots}, "
                                  f"graph={g.graph}: {exc}") from None


def _generate_into(tmp: Path, cfg: DataConfig, pm_cfg: Any, plan: dict[str, list[PlannedGroup]],
                   simulate: SimulateFn, progress: bool, simulate_batch: Any = None) -> dict[str, Any]:
    """Simulate and write every group under `tmp`, then the manifest; return the manifest."""
    total = sum(len(g.episodes) for groups in plan.values() for g in groups)
    files: dict[str, dict[str, Any]] = {}
    splits_meta: list[dict[str, Any]] = []
    with tqdm(total=total, desc="swarm-data", unit="ep", file=sys.stderr, disable=not progress,
              dynamic_ncols=True) as bar:
        for spec in cfg.splits:
            for group in plan[spec.name]:
                bar.set_postfix_str(f"{spec.name}/{group.dirname}", refresh=False)
                arrays = _simulate_group(group, cfg.steps, pm_cfg, simulate, bar, simulate_batch)
                group_dir = tmp / spec.name / group.dirname
                group_dir.mkdir(parents=True)
                for name, array in arrays.items():
                    rel = file_path(spec.name, group.dirname, name)
                    files[rel] = _write_array(tmp / rel, array)
            splits_meta.append(split_record(spec, plan[spec.name]))
    manifest = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "pointmass_config": _jsonable(dataclasses.asdict(pm_cfg)),
        "quantity_names": _quantity_names(),
        "provenance": _provenance(),
        CONTENT_KEY: None,  # filled in below, once the splits and files are known
        "fields": {name: {"dtype": dt, "shape": ["E", *shape]} for name, (dt, shape) in EPISODE_FIELDS.items()},
        "seed_derivation": SEED_DERIVATION,
        "splits": splits_meta,
        "files": files,
    }
    manifest[CONTENT_KEY] = content_sha256(manifest)
    text = json.dumps(manifest, indent=1, allow_nan=False) + "\n"
    _write_bytes(tmp / MANIFEST_NAME, text.encode("utf-8"))
    # Everything must be on disk before the rename publishes it. One sync() instead of an fsync
    # per file: ~300 fsyncs cost seconds on a busy disk, one sync() about nothing.
    os.sync()
    return manifest


def _simulate_group(group: PlannedGroup, steps: int, pm_cfg: Any, simulate: SimulateFn,
                    bar: tqdm, simulate_batch: Any = None) -> dict[str, np.ndarray]:
    """Simulate a group's episodes (own Generator each) into stacked [E, ...] arrays.

    With `simulate_batch` (physics_server.pointmass.simulate_episodes) the whole group is one call;
    otherwise (an injected `simulate`, e.g. in tests) episodes are simulated one by one."""
    n_ep = len(group.episodes)
    arrays = {
        name: np.empty(field_shape(name, n_ep, steps, group.n_robots), dtype=dt)
        for name, (dt, _) in EPISODE_FIELDS.items()
    }
    if simulate_batch is not None:
        batch = simulate_batch(pm_cfg, task=group.task, n_robots=group.n_robots, graph=group.graph,
                               rngs=[np.random.default_rng(meta.seed) for meta in group.episodes])
        for name, dest in arrays.items():
            value = np.asarray(getattr(batch, name))
            if value.shape != dest.shape or value.dtype != dest.dtype:
                raise RuntimeError(
                    f"simulate_episodes() broke the EpisodeBatch contract: {name} is "
                    f"{value.dtype}{list(value.shape)}, expected {dest.dtype}{list(dest.shape)}"
                )
            dest[...] = value
        bar.update(n_ep)
        return arrays
    for row, meta in enumerate(group.episodes):
        batch = simulate(pm_cfg, task=group.task, n_robots=group.n_robots, graph=group.graph,
                         n_episodes=1, rng=np.random.default_rng(meta.seed))
        for name, dest in arrays.items():
            value = np.asarray(getattr(batch, name))
            if value.shape != (1, *dest.shape[1:]) or value.dtype != dest.dtype:
                raise RuntimeError(
                    f"simulate() broke the EpisodeBatch contract: {name} is {value.dtype}{list(value.shape)}, "
                    f"expected {dest.dtype}{[1, *dest.shape[1:]]}"
                )
            dest[row] = value[0]
        bar.update(1)
    return arrays


def _write_array(path: Path, array: np.ndarray) -> dict[str, Any]:
    """Write one raw .npy file; return its manifest entry."""
    with open(path, "wb") as fh:
        np.save(fh, array, allow_pickle=False)
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size,
            "dtype": str(array.dtype), "shape": list(array.shape)}


def _write_bytes(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def _provenance() -> dict[str, str]:
    """Which code wrote the data: package and numpy versions, and the git commit of a checkout.

    Informational only: the dataset's identity is its content hash (training/data/identity.py),
    so editing the code without changing the data changes nothing that runs compare.
    """
    from importlib import metadata

    try:
        version = metadata.version("csjepa-swarm")
    except metadata.PackageNotFoundError:
        version = "unknown"
    provenance = {"csjepa_swarm": version, "numpy": np.__version__}
    commit = _git_commit()
    if commit is not None:
        provenance["git_commit"] = commit
    return provenance


def _git_commit() -> str | None:
    """HEAD's commit of the checkout this package runs from (None if installed elsewhere, or no git)."""
    checkout = Path(__file__).resolve().parents[2]
    if not (checkout / ".git").exists() or not (checkout / "pyproject.toml").is_file():
        return None
    try:
        done = subprocess.run(["git", "-C", str(checkout), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    commit = done.stdout.strip()
    return commit if done.returncode == 0 and len(commit) == 40 else None


def _quantity_names() -> list[str]:
    from physics_server.collective import QUANTITY_NAMES

    return list(QUANTITY_NAMES)


def _jsonable(value: Any) -> Any:
    """Make a resolved simulator config JSON-safe (tuples -> lists, numpy scalars -> Python)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value
