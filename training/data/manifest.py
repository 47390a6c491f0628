"""On-disk schema, episode planning and per-episode seeds of a swarm-data dataset.

Everything here is pure: `plan_splits(cfg)` lists every episode of every split (task, N, graph,
seed, where it is stored) from the config alone, without simulating anything, so stratification
can be checked and label draws planned without the data. The writer and the reader share the
schema constants below; docs/data_format.md describes the same layout for humans.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass

import numpy as np

from training.data.config import DataConfig, SplitSpec

FORMAT_NAME = "csjepa-swarm-dataset"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"

# Per-episode arrays (the EpisodeBatch fields minus the E axis): name -> (dtype, shape template).
# "T" = frames, "N" = robots; on disk every group file has a leading E (episodes) axis.
EPISODE_FIELDS: dict[str, tuple[str, tuple[str | int, ...]]] = {
    "positions": ("float32", ("T", "N", 2)),
    "velocities": ("float32", ("T", "N", 2)),
    "task_vectors": ("float32", ("T", "N", 2)),
    "active": ("bool", ("T", "N")),
    "adjacency": ("bool", ("T", "N", "N")),
    "targets": ("float32", ("N", 2)),
    "labels": ("float32", ("T", 10)),
    "gains": ("float32", (4,)),
}

SEED_DERIVATION = (
    "seed = SeedSequence(entropy=base_seed, spawn_key=(name_key(split), name_key(task), N, k))"
    ".generate_state(1, uint64)[0] & (2**63 - 1), name_key(s) = little-endian uint32 of sha256(s)[:4], "
    "k = index within the (split, task, N) group; episode rng = numpy.random.default_rng(seed)"
)


@dataclass(frozen=True)
class EpisodeMeta:
    """Identity of one episode of a split (docs/contracts.md)."""

    index: int  # position in the split, 0 .. len(split) - 1
    task: str
    n_robots: int
    graph: str
    seed: int  # numpy.random.default_rng(seed) reproduces the episode


@dataclass(frozen=True)
class PlannedGroup:
    """One (split, task, N) group: its episodes are stored together in one folder of .npy files."""

    split: str
    task: str
    n_robots: int
    graph: str
    dirname: str  # folder inside the split folder, e.g. "flocking-n10"
    episodes: tuple[EpisodeMeta, ...]  # row r of the group's files holds episodes[r]


def name_key(name: str) -> int:
    """A stable 32-bit integer for a name (unlike hash(), identical across processes)."""
    return int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:4], "little")


def episode_seed(base_seed: int, split: str, task: str, n_robots: int, k: int) -> int:
    """The seed of episode k of group (split, task, N); independent of generation order.

    Keyed by the within-group index k, so growing a split only appends episodes and never
    changes the seeds of the existing ones.
    """
    ss = np.random.SeedSequence(entropy=base_seed, spawn_key=(name_key(split), name_key(task), n_robots, k))
    return int(ss.generate_state(1, np.uint64)[0]) & (2**63 - 1)  # 63 bits: fits a signed int64


def group_dirname(task: str, n_robots: int) -> str:
    """Folder name of a (task, N) group inside its split folder."""
    return f"{task}-n{n_robots}"


def plan_split(cfg: DataConfig, spec: SplitSpec) -> list[PlannedGroup]:
    """Every group of one split (storage order: task-major, then N), with its episodes.

    Split indices interleave the strata (index = k * n_strata + stratum), so every prefix of a
    split is as evenly stratified over (task, N) as its length allows: a consumer that takes
    "the first k episodes" still sees every task and size.
    """
    strata = [(task, n_robots) for task in cfg.tasks for n_robots in spec.sizes]
    per_group = spec.episodes // len(strata)
    groups: list[PlannedGroup] = []
    for s, (task, n_robots) in enumerate(strata):
        metas = tuple(
            EpisodeMeta(index=k * len(strata) + s, task=task, n_robots=n_robots, graph=spec.graph,
                        seed=episode_seed(cfg.seed, spec.name, task, n_robots, k))
            for k in range(per_group)
        )
        groups.append(PlannedGroup(spec.name, task, n_robots, spec.graph, group_dirname(task, n_robots), metas))
    return groups


def plan_splits(cfg: DataConfig) -> dict[str, list[PlannedGroup]]:
    """The groups of every split of `cfg` (split order as in the config); no simulation."""
    cfg.validate()
    return {spec.name: plan_split(cfg, spec) for spec in cfg.splits}


def plan_episodes(cfg: DataConfig) -> dict[str, list[EpisodeMeta]]:
    """Every episode of every split of `cfg`, in split-index order, as Split.episodes lists them."""
    return {name: sorted((m for g in groups for m in g.episodes), key=lambda m: m.index)
            for name, groups in plan_splits(cfg).items()}


def split_record(spec: SplitSpec, groups: list[PlannedGroup]) -> dict:
    """The manifest's record of one split (its groups and episodes), as the writer stores it and
    ``Dataset.check_manifest`` rebuilds it from the config."""
    return {
        "name": spec.name, "graph": spec.graph, "sizes": list(spec.sizes), "n_episodes": spec.episodes,
        "groups": [{"dir": g.dirname, "task": g.task, "n_robots": g.n_robots, "graph": g.graph,
                    "n_episodes": len(g.episodes)} for g in groups],
        "episodes": sorted(({**dataclasses.asdict(m), "group": g.dirname, "row": row}
                            for g in groups for row, m in enumerate(g.episodes)), key=lambda e: e["index"]),
    }


def field_shape(name: str, n_episodes: int, steps: int, n_robots: int) -> tuple[int, ...]:
    """On-disk shape [E, ...] of field `name` for a group."""
    _, template = EPISODE_FIELDS[name]
    sizes = {"T": steps, "N": n_robots}
    return (n_episodes, *(sizes[d] if isinstance(d, str) else d for d in template))


def file_path(split: str, dirname: str, field_name: str) -> str:
    """Relative path (POSIX) of one group file inside the dataset folder."""
    return f"{split}/{dirname}/{field_name}.npy"
