"""Read a counterfactual-branch dataset: ``open_branch_dataset(DIR) -> BranchDataset``.

Opening reads manifest.json only: its format, its config, that its split records and file list are
exactly what that config produces, its content hash, and every file's size. ``split(name)`` reads
the split's files, each checked against its sha256, dtype and shape. Every problem is one
``BranchDatasetError`` line. See docs/branches.md.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from physics_server.branches import Branches
from swarm_common.one_line import one_line
from training.data.branch_config import BRANCH_SPLITS, BranchDataConfig, BranchEpisodePlan
from training.data.branch_writer import (BRANCH_FIELDS, BRANCH_FORMAT_NAME, BRANCH_FORMAT_VERSION, BRANCH_PREFIX,
                                         episode_files, split_records)
from training.data.identity import CONTENT_KEY, content_sha256
from training.data.manifest import EPISODE_FIELDS, MANIFEST_NAME, EpisodeMeta
from training.data.reader import Episode


class BranchDatasetError(ValueError):
    """A branch dataset folder is missing, corrupt, or does not match its manifest (one line)."""


@dataclass(frozen=True)
class BranchEpisode:
    """One episode of a branch split: the episode itself and its branches."""

    index: int
    task: str
    n_robots: int
    seed: int
    episode: Episode    # the whole episode, as training.data.reader reads a swarm-data episode
    branches: Branches  # every plan's branch at each context frame


class BranchDataset:
    """A branch dataset folder: its config, manifest and content hash; splits read on demand."""

    def __init__(self, root: Path, manifest: dict[str, Any], config: BranchDataConfig):
        self.root = root
        self.manifest = manifest
        self.config = config
        self.sha256: str = manifest[CONTENT_KEY]  # content hash (training/data/identity.py)

    @property
    def splits(self) -> list[str]:
        """Split names (train, test)."""
        return list(BRANCH_SPLITS)

    def __repr__(self) -> str:
        return f"BranchDataset({str(self.root)!r}, world={self.config.world!r}, sha256={self.sha256[:12]})"

    def split(self, name: str) -> list[BranchEpisode]:
        """Every episode of split ``name``, read and checked (BranchDatasetError on a bad file)."""
        if name not in BRANCH_SPLITS:
            raise BranchDatasetError(f"{self.root}: no split {name!r} (available: {', '.join(BRANCH_SPLITS)})")
        return [self._load(plan) for plan in self.config.plan(name)]

    def _load(self, plan: BranchEpisodePlan) -> BranchEpisode:
        arrays = {Path(rel).stem: self._read(rel, dtype, shape)
                  for rel, (dtype, shape) in episode_files(plan, self.config).items()}
        meta = EpisodeMeta(index=plan.index, task=plan.task, n_robots=plan.n_robots, graph=plan.graph,
                           seed=plan.seed)
        episode = Episode(**{name: arrays[name] for name in EPISODE_FIELDS}, meta=meta)
        branches = Branches(**{name: arrays[BRANCH_PREFIX + name] for name in BRANCH_FIELDS})
        if not np.array_equal(branches.alphas, self.config.family.alphas()):
            raise BranchDatasetError(f"{self.root / plan.split / plan.dirname}: its plans (branch_alphas) are not "
                                     "its config's family; the dataset is corrupt")
        return BranchEpisode(index=plan.index, task=plan.task, n_robots=plan.n_robots, seed=plan.seed,
                             episode=episode, branches=branches)

    def _read(self, rel: str, dtype: str, shape: list[int]) -> np.ndarray:
        path = self.root / rel
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise BranchDatasetError(f"{path}: cannot read ({exc.strerror}); the dataset is incomplete") from None
        if hashlib.sha256(data).hexdigest() != self.manifest["files"][rel]["sha256"]:
            raise BranchDatasetError(f"{path}: sha256 does not match the manifest; the dataset is corrupt")
        try:
            array = np.load(io.BytesIO(data), allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise BranchDatasetError(f"{path}: not a .npy file ({one_line(exc, limit=120)}); corrupt") from None
        if str(array.dtype) != dtype or list(array.shape) != shape:
            raise BranchDatasetError(f"{path}: holds {array.dtype}{list(array.shape)}, the config gives "
                                     f"{dtype}{shape}; the dataset is corrupt")
        array.flags.writeable = False
        return array


def open_branch_dataset(path: str | os.PathLike) -> BranchDataset:
    """Open the branch dataset at ``path``; one BranchDatasetError line if it is missing or malformed."""
    root = Path(path)
    where = root / MANIFEST_NAME
    if not root.is_dir():
        raise BranchDatasetError(f"{root}: no such dataset folder (create one with swarm-data branches --out {root})")
    try:
        manifest = json.loads(where.read_bytes())
    except OSError:
        raise BranchDatasetError(f"{root}: no {MANIFEST_NAME}; not a branch dataset (or an interrupted write)") from None
    except ValueError as exc:
        raise BranchDatasetError(f"{where}: not valid JSON ({one_line(exc, limit=120)}); corrupt") from None
    if not isinstance(manifest, dict) or manifest.get("format") != BRANCH_FORMAT_NAME:
        raise BranchDatasetError(f"{where}: not a {BRANCH_FORMAT_NAME} manifest")
    if manifest.get("format_version") != BRANCH_FORMAT_VERSION:
        raise BranchDatasetError(f"{where}: format version {manifest.get('format_version')!r} is not supported "
                                 f"(this reader reads {BRANCH_FORMAT_VERSION})")
    try:
        config = BranchDataConfig.from_dict(manifest["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise BranchDatasetError(f"{where}: invalid config ({one_line(exc, limit=160)}); corrupt manifest") from None
    if manifest.get("splits") != split_records(config):
        raise BranchDatasetError(f"{where}: its splits do not match its config; the manifest was edited")
    files = manifest.get("files")
    expected = {rel: spec for name in BRANCH_SPLITS for plan in config.plan(name)
                for rel, spec in episode_files(plan, config).items()}
    if not isinstance(files, dict) or set(files) != set(expected):
        raise BranchDatasetError(f"{where}: its file list does not match its config; the manifest was edited")
    for rel, (dtype, shape) in expected.items():
        entry = files[rel]
        if not isinstance(entry, dict) or entry.get("dtype") != dtype or entry.get("shape") != shape \
                or not isinstance(entry.get("sha256"), str) or not isinstance(entry.get("bytes"), int):
            raise BranchDatasetError(f"{where}: entry {rel} does not match its config (want {dtype}{shape}); "
                                     "the manifest was edited")
    if manifest.get(CONTENT_KEY) != content_sha256(manifest):
        raise BranchDatasetError(f"{where}: {CONTENT_KEY} does not match the files and splits it lists; "
                                 "the manifest was edited")
    for rel, entry in files.items():
        try:
            size = (root / rel).stat().st_size
        except OSError:
            raise BranchDatasetError(f"{root / rel}: missing; the dataset is incomplete (regenerate it)") from None
        if size != entry["bytes"]:
            raise BranchDatasetError(f"{root / rel}: {size} bytes, the manifest says {entry['bytes']}; corrupt")
    return BranchDataset(root, manifest, config)
