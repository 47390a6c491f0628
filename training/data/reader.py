"""Read a swarm-data dataset lazily: `open_dataset(DIR) -> Dataset` (docs/contracts.md).

Opening reads only manifest.json and stats the files it lists. Each group file is memory mapped
(read-only) on first use, so `Split.load(i)` touches only the pages of episode i. The arrays an
Episode holds are read-only views into those maps; copy them (np.array) before modifying.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from swarm_common.one_line import one_line
from training.data.manifest import (
    EPISODE_FIELDS,
    FORMAT_NAME,
    FORMAT_VERSION,
    MANIFEST_NAME,
    EpisodeMeta,
    file_path,
)
from training.data.identity import CONTENT_KEY, content_sha256, dataset_identity


class DatasetError(Exception):
    """A dataset folder is missing, corrupt, or of an unsupported format (one-line message)."""


@dataclass(frozen=True)
class Episode:
    """One episode: the EpisodeBatch fields without the E axis, plus its identity."""

    positions: np.ndarray  # [T, N, 2] float32, normalised
    velocities: np.ndarray  # [T, N, 2] float32, normalised
    task_vectors: np.ndarray  # [T, N, 2] float32
    active: np.ndarray  # [T, N] bool
    adjacency: np.ndarray  # [T, N, N] bool, communication graph at frame t
    targets: np.ndarray  # [N, 2] float32 (NaN for flocking)
    labels: np.ndarray  # [T, 10] float32, collective_state of frame t
    gains: np.ndarray  # [4] float32 (alignment, cohesion, separation, cruise)
    meta: EpisodeMeta

    @property
    def n_steps(self) -> int:
        """Frames T."""
        return int(self.positions.shape[0])

    @property
    def n_robots(self) -> int:
        """Robots N."""
        return int(self.positions.shape[1])

    def observations(self) -> np.ndarray:
        """Per-robot observations [T, N, 10] float32 (docs/contracts.md observation table)."""
        from physics_server.observation import build_observation

        obs = build_observation(self.positions, self.velocities, self.task_vectors, self.active)  # [T, N, 10]
        return np.asarray(obs, dtype=np.float32)


class Split:
    """The episodes of one split; `load(i)` memory-maps only what episode i needs."""

    def __init__(self, dataset: "Dataset", entry: dict[str, Any]):
        self._dataset = dataset
        self.name: str = entry["name"]
        self.graph: str = entry["graph"]
        self.sizes: tuple[int, ...] = tuple(entry["sizes"])
        self._groups = {g["dir"]: g for g in entry["groups"]}
        self._rows: list[tuple[str, int]] = []
        self.episodes: list[EpisodeMeta] = []
        for k, ep in enumerate(entry["episodes"]):
            if ep["index"] != k or ep["group"] not in self._groups:
                raise DatasetError(f"{dataset.root}: manifest episode list of split {self.name} is inconsistent")
            self.episodes.append(EpisodeMeta(index=ep["index"], task=ep["task"], n_robots=ep["n_robots"],
                                             graph=ep["graph"], seed=ep["seed"]))
            self._rows.append((ep["group"], ep["row"]))
        self._maps: dict[tuple[str, str], np.ndarray] = {}  # (group, field) -> read-only memmap [E, ...]

    def __len__(self) -> int:
        return len(self.episodes)

    def __iter__(self) -> Iterator[Episode]:
        return (self.load(i) for i in range(len(self)))

    def __repr__(self) -> str:
        return f"Split({self.name!r}, graph={self.graph!r}, sizes={self.sizes}, episodes={len(self)})"

    def load(self, i: int) -> Episode:
        """Episode i of this split, as read-only memory-mapped arrays."""
        if not isinstance(i, (int, np.integer)) or not 0 <= i < len(self):
            raise IndexError(f"split {self.name} has {len(self)} episodes; index {i!r} is out of range")
        group, row = self._rows[int(i)]
        arrays = {name: self._map(group, name)[row] for name in EPISODE_FIELDS}
        return Episode(**arrays, meta=self.episodes[int(i)])

    def _map(self, group: str, field_name: str) -> np.ndarray:
        key = (group, field_name)
        if key not in self._maps:
            rel = file_path(self.name, group, field_name)
            expected = self._dataset.manifest["files"][rel]
            path = self._dataset.root / rel
            try:
                array = np.load(path, mmap_mode="r", allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise DatasetError(f"{path}: cannot memory-map ({exc}); the dataset is corrupt") from None
            if list(array.shape) != expected["shape"] or str(array.dtype) != expected["dtype"]:
                raise DatasetError(
                    f"{path}: holds {array.dtype}{list(array.shape)} but the manifest says "
                    f"{expected['dtype']}{expected['shape']}; the dataset is corrupt"
                )
            self._maps[key] = np.asarray(array)  # plain ndarray view of the read-only map
        return self._maps[key]


class Dataset:
    """A dataset folder: its manifest and its splits (opened lazily)."""

    def __init__(self, root: Path, manifest: dict[str, Any], manifest_sha256: str):
        self.root = root
        self.manifest = manifest
        self.manifest_sha256 = manifest_sha256  # the dataset's identity (training/data/identity.py)
        self._entries = {s["name"]: s for s in manifest["splits"]}
        self._splits: dict[str, Split] = {}

    @property
    def splits(self) -> list[str]:
        """Split names, in the order they were generated."""
        return list(self._entries)

    def split(self, name: str) -> Split:
        """The split called `name` (DatasetError listing the available ones if absent)."""
        if name not in self._entries:
            raise DatasetError(f"{self.root}: no split {name!r} (available: {', '.join(self._entries)})")
        if name not in self._splits:
            self._splits[name] = Split(self, self._entries[name])
        return self._splits[name]

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, splits={self.splits}, manifest_sha256={self.manifest_sha256[:12]})"

    def check_manifest(self) -> None:
        """Check the manifest against its own ``config``; DatasetError (one line) on a mismatch.

        File hashes (``verify``) cannot catch an edited manifest, whose content hash is the
        dataset's identity: the splits, groups, episode seeds and file shapes it lists must be
        exactly what ``plan_splits(config)`` derives, so an edited config (seed, steps, sizes, ...) or episode
        entry is refused. Fields not derived from the config (pointmass_config, provenance) are
        not covered. Cheap: no data file is read.
        """
        from training.data.config import DataConfig
        from training.data.manifest import field_shape, plan_splits, split_record

        where = self.root / MANIFEST_NAME
        try:
            cfg = DataConfig.from_dict(self.manifest["config"])
            plan = plan_splits(cfg)
        except (ValueError, TypeError, KeyError, AttributeError) as exc:  # DataConfig's ConfigError is a ValueError
            raise DatasetError(f"{where}: invalid config ({one_line(exc, limit=160)}); the manifest is corrupt") from None
        expected_files: dict[str, tuple[str, list[int]]] = {}
        expected_splits = []
        for spec in cfg.splits:  # the same records, in the same order, as the writer's manifest
            groups = plan[spec.name]
            expected_splits.append(split_record(spec, groups))
            for g in groups:
                for name, (dtype, _) in EPISODE_FIELDS.items():
                    shape = list(field_shape(name, len(g.episodes), cfg.steps, g.n_robots))
                    expected_files[file_path(spec.name, g.dirname, name)] = (dtype, shape)
        listed = self.manifest["splits"]
        if [s.get("name") if isinstance(s, dict) else s for s in listed] != [s["name"] for s in expected_splits]:
            raise DatasetError(f"{where}: its split list does not match its config; the manifest was edited")
        for have, want in zip(listed, expected_splits):
            for key, value in want.items():
                if have.get(key) != value:
                    raise DatasetError(f"{where}: split {want['name']}: {key!r} does not match the manifest's config "
                                       f"(seed {cfg.seed}, steps {cfg.steps}); the manifest was edited")
        files = self.manifest["files"]
        for rel, (dtype, shape) in expected_files.items():
            entry = files.get(rel)
            if not isinstance(entry, dict) or entry.get("dtype") != dtype or entry.get("shape") != shape:
                raise DatasetError(f"{where}: entry {rel} does not match the manifest's config "
                                   f"(want {dtype}{shape}); the manifest was edited")
        extra = sorted(set(files) - set(expected_files))
        if extra:
            raise DatasetError(f"{where}: lists {extra[0]}, which its config does not produce; the manifest was edited")

    def verify(self) -> int:
        """Check every listed file's sha256; DatasetError on the first mismatch. Returns files checked."""
        for rel, entry in self.manifest["files"].items():
            path = self.root / rel
            try:
                with open(path, "rb") as fh:
                    digest = hashlib.file_digest(fh, "sha256").hexdigest()
            except OSError as exc:
                raise DatasetError(f"{path}: cannot read ({exc.strerror})") from None
            if digest != entry["sha256"]:
                raise DatasetError(f"{path}: sha256 mismatch (file {digest[:12]}, manifest {entry['sha256'][:12]})")
        return len(self.manifest["files"])


def open_dataset(path: str | os.PathLike) -> Dataset:
    """Open the dataset folder at `path`; one clear DatasetError if it is missing or malformed."""
    root = Path(path)
    manifest_path = root / MANIFEST_NAME
    if not root.is_dir():
        raise DatasetError(f"{root}: no such dataset folder (create one with swarm-data --out {root})")
    try:
        raw = manifest_path.read_bytes()
    except OSError:
        raise DatasetError(f"{root}: no {MANIFEST_NAME}; not a swarm-data dataset (or an interrupted write)") from None
    try:
        manifest = json.loads(raw)
    except ValueError as exc:
        raise DatasetError(f"{manifest_path}: not valid JSON ({exc.msg} at line {exc.lineno}); corrupt") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        raise DatasetError(f"{manifest_path}: not a {FORMAT_NAME} manifest")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise DatasetError(f"{manifest_path}: format version {version!r} is not supported (this reader reads {FORMAT_VERSION})")
    _check_structure(root, manifest)
    if CONTENT_KEY in manifest and manifest[CONTENT_KEY] != content_sha256(manifest):
        raise DatasetError(f"{manifest_path}: {CONTENT_KEY} does not match the files and splits it lists; "
                           "the manifest was edited")
    return Dataset(root, manifest, dataset_identity(manifest, raw))


# What the reader indexes in each manifest record, and the type it needs there. A manifest of the
# right format but edited (or damaged) by hand must be one DatasetError line, not a KeyError or
# AttributeError from deep inside Split or verify().
_SPLIT_SCHEMA = {"name": "str", "graph": "str", "sizes": "int list", "groups": "list", "episodes": "list"}
_GROUP_SCHEMA = {"dir": "str"}
_EPISODE_SCHEMA = {"index": "int", "task": "str", "n_robots": "int", "graph": "str", "seed": "int",
                   "group": "str", "row": "int"}
_FILE_SCHEMA = {"sha256": "str", "bytes": "int", "dtype": "str", "shape": "int list"}


def _is_count(value: Any) -> bool:
    # bool is an int subclass, and a negative row or index would silently pick another episode.
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


_KINDS: dict[str, tuple[Any, str]] = {
    "str": (lambda v: isinstance(v, str), "a string"),
    "int": (_is_count, "a non-negative integer"),
    "list": (lambda v: isinstance(v, list), "a list"),
    "int list": (lambda v: isinstance(v, list) and all(_is_count(x) for x in v), "a list of non-negative integers"),
    "dict": (lambda v: isinstance(v, dict), "a mapping"),
}


def _expect(where: Path, label: str, value: Any, kind: str) -> None:
    """DatasetError unless `value` (manifest item `label`) is of `kind` (a key of _KINDS)."""
    ok, wanted = _KINDS[kind]
    if not ok(value):
        raise DatasetError(f"{where}: {label} must be {wanted}, got {_short(value)}; corrupt manifest")


def _expect_record(where: Path, label: str, record: Any, schema: dict[str, str]) -> None:
    """DatasetError unless `record` is a mapping holding every key of `schema` with its kind."""
    _expect(where, label, record, "dict")
    for key, kind in schema.items():
        if key not in record:
            raise DatasetError(f"{where}: {label} is missing key {key!r}; corrupt manifest")
        _expect(where, f"{label}.{key}", record[key], kind)


def _check_structure(root: Path, manifest: dict[str, Any]) -> None:
    """Cheap checks at open time: every field the reader indexes is present and of the right type,
    every expected file is listed, exists and has the right size. DatasetError (one line) otherwise."""
    where = root / MANIFEST_NAME
    for key in ("config", "splits", "files"):
        if key not in manifest:
            raise DatasetError(f"{where}: missing key {key!r}; corrupt manifest")
    _expect(where, "config", manifest["config"], "dict")
    _expect(where, "splits", manifest["splits"], "list")
    _expect(where, "files", manifest["files"], "dict")
    files = manifest["files"]
    for rel, entry in files.items():
        label = f"files[{rel!r}]"
        parts = Path(rel).parts
        if not parts or Path(rel).is_absolute() or ".." in parts:  # keep every read inside the folder
            raise DatasetError(f"{where}: {label} is not a path inside the dataset; corrupt manifest")
        _expect_record(where, label, entry, _FILE_SCHEMA)
    names: set[str] = set()
    for s, split in enumerate(manifest["splits"]):
        label = f"splits[{s}]"
        _expect_record(where, label, split, _SPLIT_SCHEMA)
        if split["name"] in names:
            raise DatasetError(f"{where}: split {split['name']!r} is listed twice; corrupt manifest")
        names.add(split["name"])
        rows: dict[str, int] = {}  # group dir -> episodes its files hold
        for g, group in enumerate(split["groups"]):
            _expect_record(where, f"{label}.groups[{g}]", group, _GROUP_SCHEMA)
            held = []
            for name in EPISODE_FIELDS:
                rel = file_path(split["name"], group["dir"], name)
                if rel not in files:
                    raise DatasetError(f"{where}: does not list {rel}; corrupt manifest")
                if not files[rel]["shape"]:
                    raise DatasetError(f"{where}: files[{rel!r}].shape has no episode axis; corrupt manifest")
                held.append(files[rel]["shape"][0])
            rows[group["dir"]] = min(held)
        for e, episode in enumerate(split["episodes"]):
            ep_label = f"{label}.episodes[{e}]"
            _expect_record(where, ep_label, episode, _EPISODE_SCHEMA)
            if episode["group"] in rows and episode["row"] >= rows[episode["group"]]:
                raise DatasetError(f"{where}: {ep_label}.row {episode['row']} is past the end of group "
                                   f"{episode['group']} ({rows[episode['group']]} episodes); corrupt manifest")
    for rel, entry in files.items():
        path = root / rel
        try:
            size = path.stat().st_size
        except OSError:
            raise DatasetError(f"{path}: missing; the dataset is incomplete (verify or regenerate it)") from None
        if size != entry["bytes"]:
            raise DatasetError(f"{path}: {size} bytes, manifest says {entry['bytes']}; the dataset is corrupt")


def _short(value: Any) -> str:
    """repr of a manifest value, cut to 60 characters so the error stays one readable line."""
    text = one_line(repr(value))
    return text if len(text) <= 60 else text[:57] + "..."
