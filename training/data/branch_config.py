"""Typed configuration of a counterfactual-branch dataset (``swarm-data branches``) and its presets.

A ``BranchDataConfig`` fully determines a branch dataset: the world, the base seed, the tasks, the
graph, the plan family (a PlanFamily or a PlanGrid), the history a context needs, and for each split (train, test) its swarm
sizes, episode count and context frames per episode. Episode k of a split has size
sizes[k * len(sizes) // episodes] (sizes spread evenly) and task tasks[k % len(tasks)], and its own
seed (``branch_episode_seed``); its context frames are ``context_frames`` (evenly spaced over the
frames that have a full history before and a full plan after). See docs/branches.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from physics_server.branches import HISTORY_FRAMES, PlanFamily, PlanGrid, family_from_dict
from physics_server.pointmass_config import PointMassConfig
from physics_server.worlds import DEFAULT_WORLD, WORLDS, get_world
from swarm_common.strict_keys import checked_fields
from training.data.config import ConfigError
from training.data.manifest import name_key

BRANCH_SPLITS: tuple[str, ...] = ("train", "test")
BRANCH_SEED_KEY = "branches"
"""First spawn key of every branch episode seed: keeps them apart from the regular datasets'."""
BRANCH_SEED_DERIVATION = (
    "seed = SeedSequence(entropy=base_seed, spawn_key=(name_key('branches'), name_key(split), k))"
    ".generate_state(1, uint64)[0] & (2**63 - 1), name_key(s) = little-endian uint32 of sha256(s)[:4], "
    "k = index within the split; episode rng = numpy.random.default_rng(seed)"
)


def _is_int(value: Any, low: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


@dataclass(frozen=True)
class BranchSplitSpec:
    """One split: swarm sizes (spread evenly over its episodes), episodes, context frames each."""

    sizes: tuple[int, ...]
    episodes: int
    contexts: int

    def validate(self, name: str) -> None:
        """ConfigError (one line) if a field is malformed."""
        if not self.sizes or len(set(self.sizes)) != len(self.sizes):
            raise ConfigError(f"{name}.sizes must be distinct and not empty, got {list(self.sizes)}")
        for n in self.sizes:
            if not _is_int(n, 2):
                raise ConfigError(f"{name}.sizes: every size must be an integer >= 2, got {n!r}")
        if not _is_int(self.episodes, 1) or self.episodes < len(self.sizes):
            raise ConfigError(f"{name}.episodes must be an integer >= {len(self.sizes)} (one per size at least), "
                              f"got {self.episodes!r}")
        if not _is_int(self.contexts, 1):
            raise ConfigError(f"{name}.contexts must be a positive integer, got {self.contexts!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (sizes as a list)."""
        return {"sizes": list(self.sizes), "episodes": self.episodes, "contexts": self.contexts}

    @classmethod
    def from_dict(cls, data: Any, name: str) -> "BranchSplitSpec":
        """Build from a dict; unknown or missing keys are a ConfigError."""
        if isinstance(data, BranchSplitSpec):
            return data
        kwargs = checked_fields(cls, data, what=f"split {name}", error=ConfigError)
        missing = sorted({f.name for f in dataclasses.fields(cls)} - set(kwargs))
        if missing:
            raise ConfigError(f"split {name} is missing key(s): {', '.join(missing)}")
        if not isinstance(kwargs["sizes"], (list, tuple)):
            raise ConfigError(f"{name}.sizes must be a list, got {kwargs['sizes']!r}")
        return cls(sizes=tuple(kwargs["sizes"]), episodes=kwargs["episodes"], contexts=kwargs["contexts"])


@dataclass(frozen=True)
class BranchEpisodePlan:
    """Identity of one episode of a branch split: what the writer simulates, the reader checks."""

    split: str
    index: int
    task: str
    n_robots: int
    graph: str
    seed: int
    context_frames: tuple[int, ...]

    @property
    def dirname(self) -> str:
        """Folder of the episode's files inside its split folder."""
        return f"{self.index:03d}-{self.task}-n{self.n_robots}"


@dataclass(frozen=True)
class BranchDataConfig:
    """The branch dataset. ``steps`` None takes the world's episode length."""

    world: str = DEFAULT_WORLD
    seed: int = 0
    tasks: tuple[str, ...] = ("flocking", "formation", "coverage")
    graph: str = "small_world"
    family: PlanFamily | PlanGrid = field(default_factory=PlanFamily)
    context: int = HISTORY_FRAMES
    steps: int | None = None
    train: BranchSplitSpec = BranchSplitSpec(sizes=(8, 16), episodes=12, contexts=6)
    test: BranchSplitSpec = BranchSplitSpec(sizes=(8, 16, 32), episodes=12, contexts=6)

    def validate(self) -> "BranchDataConfig":
        """ConfigError (one line) on any invalid value; return self for chaining."""
        from physics_server.graphs import GRAPHS
        from physics_server.tasks import TASKS

        if not _is_int(self.seed, 0):
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.world not in WORLDS:
            raise ConfigError(f"unknown world {self.world!r} (known: {', '.join(WORLDS)})")
        if not self.tasks or len(set(self.tasks)) != len(self.tasks):
            raise ConfigError(f"tasks must be distinct and not empty, got {list(self.tasks)}")
        for task in self.tasks:
            if task not in TASKS:
                raise ConfigError(f"unknown task {task!r} (known: {', '.join(TASKS)})")
        if self.graph not in GRAPHS:
            raise ConfigError(f"unknown graph {self.graph!r} (known: {', '.join(GRAPHS)})")
        if not isinstance(self.family, (PlanFamily, PlanGrid)):
            raise ConfigError(f"family must be a PlanFamily or a PlanGrid, got {type(self.family).__name__}")
        if not _is_int(self.context, 1):
            raise ConfigError(f"context must be a positive integer, got {self.context!r}")
        if self.steps is not None and not _is_int(self.steps, 1):
            raise ConfigError(f"steps must be a positive integer, got {self.steps!r}")
        for name in BRANCH_SPLITS:
            spec = self.split(name)
            spec.validate(name)
            self.context_frames(spec.contexts, split=name)  # the contexts must fit the episode
        return self

    @property
    def n_steps(self) -> int:
        """Frames per episode: ``steps``, or the world's."""
        return self.steps if self.steps is not None else get_world(self.world).pointmass.steps

    def resolved(self) -> "BranchDataConfig":
        """This config with ``steps`` filled in (what a manifest records)."""
        return dataclasses.replace(self, steps=self.n_steps).validate()

    def pointmass(self) -> PointMassConfig:
        """The world's point-mass configuration with this config's episode length."""
        return dataclasses.replace(get_world(self.world).pointmass, steps=self.n_steps)

    def split(self, name: str) -> BranchSplitSpec:
        """The spec of split ``name`` (ConfigError if it is not train or test)."""
        if name not in BRANCH_SPLITS:
            raise ConfigError(f"no branch split {name!r} (splits: {', '.join(BRANCH_SPLITS)})")
        return getattr(self, name)

    def context_frames(self, contexts: int, split: str = "") -> np.ndarray:
        """Context frames [C] int64: linspace(context - 1, steps - 1 - S, C) rounded; ConfigError if
        they do not fit the episode or two coincide."""
        lo, hi = self.context - 1, self.n_steps - 1 - self.family.horizon
        where = f"{split}.contexts: " if split else ""
        if hi < lo:
            raise ConfigError(f"{where}no context fits: {self.n_steps}-frame episodes leave no frame with "
                              f"{self.context} frames of history and a {self.family.horizon}-step plan after")
        frames = np.rint(np.linspace(lo, hi, contexts)).astype(np.int64)
        if len(np.unique(frames)) != contexts:
            raise ConfigError(f"{where}{contexts} distinct context frames do not fit in frames {lo}..{hi}")
        return frames

    def plan(self, name: str) -> list[BranchEpisodePlan]:
        """Every episode of split ``name`` in index order (no simulation)."""
        spec = self.split(name)
        frames = tuple(int(t) for t in self.context_frames(spec.contexts, split=name))
        return [BranchEpisodePlan(split=name, index=k, task=self.tasks[k % len(self.tasks)],
                                  n_robots=spec.sizes[k * len(spec.sizes) // spec.episodes], graph=self.graph,
                                  seed=branch_episode_seed(self.seed, name, k), context_frames=frames)
                for k in range(spec.episodes)]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict; inverse of from_dict. A PlanFamily is written without its ``kind`` (a
        family without one is a PlanFamily), so sequence-family manifests keep their bytes."""
        family = self.family.to_dict()
        if isinstance(self.family, PlanFamily):
            family.pop("kind")
        return {"world": self.world, "seed": self.seed, "tasks": list(self.tasks), "graph": self.graph,
                "family": family, "context": self.context, "steps": self.steps,
                **{name: self.split(name).to_dict() for name in BRANCH_SPLITS}}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "BranchDataConfig":
        """Build and validate from a dict; unknown keys (at any level) are a ConfigError."""
        kwargs: dict[str, Any] = checked_fields(cls, data, what="branch data config", error=ConfigError)
        if "tasks" in kwargs:
            if not isinstance(kwargs["tasks"], (list, tuple)) or not all(isinstance(t, str) for t in kwargs["tasks"]):
                raise ConfigError(f"tasks must be a list of names, got {kwargs['tasks']!r}")
            kwargs["tasks"] = tuple(kwargs["tasks"])
        if "family" in kwargs and not isinstance(kwargs["family"], (PlanFamily, PlanGrid)):
            try:
                kwargs["family"] = family_from_dict(kwargs["family"])
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"family: {exc}") from None
        for name in BRANCH_SPLITS:
            if name in kwargs:
                kwargs[name] = BranchSplitSpec.from_dict(kwargs[name], name)
        return cls(**kwargs).validate()


def branch_episode_seed(base_seed: int, split: str, k: int) -> int:
    """The seed of episode k of branch split ``split`` (BRANCH_SEED_DERIVATION)."""
    ss = np.random.SeedSequence(entropy=base_seed, spawn_key=(name_key(BRANCH_SEED_KEY), name_key(split), k))
    return int(ss.generate_state(1, np.uint64)[0]) & (2**63 - 1)  # 63 bits: fits a signed int64


def paper() -> BranchDataConfig:
    """The value study's branches in the default world (v2)."""
    return BranchDataConfig().validate()


def paper_v1() -> BranchDataConfig:
    """The same in world v1."""
    return BranchDataConfig(world="v1").validate()


def smoke() -> BranchDataConfig:
    """A tiny family for tests: 40-frame episodes, 5 episodes of 2 contexts."""
    return BranchDataConfig(steps=40, train=BranchSplitSpec(sizes=(6, 8), episodes=2, contexts=2),
                            test=BranchSplitSpec(sizes=(6, 8, 10), episodes=3, contexts=2)).validate()


def planner() -> BranchDataConfig:
    """The closed-loop planner's branches in the default world (v2): the 5 x 5 cohesion x cruise
    grid held for 8 steps, 24 train episodes of 8 contexts (N 8, 16), 12 test episodes of 6."""
    return BranchDataConfig(family=PlanGrid(), train=BranchSplitSpec(sizes=(8, 16), episodes=24, contexts=8),
                            test=BranchSplitSpec(sizes=(8, 16, 32), episodes=12, contexts=6)).validate()


def planner_v1() -> BranchDataConfig:
    """The same in world v1."""
    return dataclasses.replace(planner(), world="v1").validate()


def planner_smoke() -> BranchDataConfig:
    """The grid on the smoke preset's tiny episodes: 40 frames, 5 episodes of 2 contexts."""
    return dataclasses.replace(smoke(), family=PlanGrid(hold_steps=8)).validate()


BRANCH_PRESETS = {"paper": paper, "paper-v1": paper_v1, "smoke": smoke,
                  "planner": planner, "planner-v1": planner_v1, "planner-smoke": planner_smoke}


def branch_preset(name: str) -> BranchDataConfig:
    """The preset called ``name`` (ConfigError if unknown)."""
    try:
        return BRANCH_PRESETS[name]()
    except KeyError:
        raise ConfigError(f"unknown preset {name!r} (expected one of {', '.join(BRANCH_PRESETS)})") from None
