"""Typed configuration of a dataset family (the paper's Table II) and its presets.

A `DataConfig` fully determines a dataset: which splits exist, which graph and swarm sizes each
uses, how many episodes it holds, the episode length, the process noise, the base seed and any
extra point-mass simulator overrides. Everything the writer does is a pure function of it, so
the resolved config is recorded in the manifest and the same config gives byte-identical files.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from swarm_common.strict_keys import checked_fields

# Fixed split names of the label-efficiency family (docs/contracts.md).
SPLIT_NAMES: tuple[str, ...] = ("train", "model_selection", "id_test", "ring", "mutual_knn", "size_ood")

# The world of every dataset recorded before DataConfig had a world field.
LEGACY_WORLD = "v1"

# A 16-frame window predicting t+4 needs at least 16 + 4 frames.
MIN_STEPS = 20


class ConfigError(ValueError):
    """A config value or key is invalid; the message is one line meant for the user."""


@dataclass(frozen=True)
class SplitSpec:
    """One split: its graph family, swarm sizes and total episode count.

    Episodes are stratified evenly over (task, N): `episodes` must be a multiple of
    len(tasks) * len(sizes) so every stratum gets the same number.
    """

    name: str
    graph: str
    sizes: tuple[int, ...]
    episodes: int

    def validate_fields(self) -> None:
        """Raise ConfigError (one line) if a field is malformed (stratification: see below)."""
        if self.name not in SPLIT_NAMES:
            raise ConfigError(f"unknown split name {self.name!r} (expected one of {', '.join(SPLIT_NAMES)})")
        if not self.graph or not isinstance(self.graph, str):
            raise ConfigError(f"split {self.name}: graph must be a non-empty string")
        if not self.sizes:
            raise ConfigError(f"split {self.name}: sizes must not be empty")
        if len(set(self.sizes)) != len(self.sizes):
            raise ConfigError(f"split {self.name}: sizes must be distinct, got {list(self.sizes)}")
        for n in self.sizes:
            if not isinstance(n, int) or isinstance(n, bool) or n < 2:
                raise ConfigError(f"split {self.name}: every size must be an integer >= 2, got {n!r}")
        if not isinstance(self.episodes, int) or isinstance(self.episodes, bool) or self.episodes < 1:
            raise ConfigError(f"split {self.name}: episodes must be a positive integer, got {self.episodes!r}")

    def stratification_problem(self, n_tasks: int) -> str | None:
        """``"NAME: E episodes cannot be stratified ..."`` if ``episodes`` is not a multiple of
        tasks x sizes, else None."""
        strata = n_tasks * len(self.sizes)
        if self.episodes % strata == 0:
            return None
        nearest = max(strata, round(self.episodes / strata) * strata)
        return (f"{self.name}: {self.episodes} episodes cannot be stratified over {n_tasks} tasks x "
                f"{len(self.sizes)} sizes = {strata} strata (use a multiple of {strata}, e.g. {nearest})")


def _episodes_per_group(spec: SplitSpec, n_tasks: int) -> int:
    return spec.episodes // (n_tasks * len(spec.sizes))


@dataclass(frozen=True)
class DataConfig:
    """The whole dataset family. Defaults are the paper's settings (Table II, Sec. IV-A)."""

    seed: int = 0
    world: str = "v2"  # physics_server.worlds: the world the episodes are drawn in
    tasks: tuple[str, ...] = ("flocking", "formation", "coverage")
    steps: int = 200  # frames per episode (0.1 s model steps)
    process_noise: float = 0.02  # paper: process noise 0.02, no observation noise
    splits: tuple[SplitSpec, ...] = field(
        default_factory=lambda: (
            SplitSpec("train", "small_world", (10, 18), 120),
            SplitSpec("model_selection", "small_world", (10, 18), 30),
            SplitSpec("id_test", "small_world", (10, 18), 30),
            SplitSpec("ring", "ring", (10, 18), 30),
            SplitSpec("mutual_knn", "mutual_knn", (10, 18), 30),
            SplitSpec("size_ood", "small_world", (36, 72, 108), 27),
        )
    )
    # Extra PointMassConfig field overrides (name -> value), applied after steps/process_noise.
    pointmass: Mapping[str, Any] = field(default_factory=dict)

    def validate(self) -> "DataConfig":
        """Raise ConfigError (one line) on any invalid value; return self for chaining."""
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        from physics_server.worlds import WORLDS  # lazy: `swarm-data --help` stays light

        if self.world not in WORLDS:
            raise ConfigError(f"unknown world {self.world!r} (known: {', '.join(WORLDS)})")
        if not self.tasks:
            raise ConfigError("tasks must not be empty")
        if len(set(self.tasks)) != len(self.tasks):
            raise ConfigError(f"tasks must be distinct, got {list(self.tasks)}")
        if not isinstance(self.steps, int) or isinstance(self.steps, bool) or self.steps < MIN_STEPS:
            raise ConfigError(f"steps must be an integer >= {MIN_STEPS} (16-frame window + horizon 4), got {self.steps!r}")
        if not isinstance(self.process_noise, (int, float)) or isinstance(self.process_noise, bool) \
                or not (self.process_noise >= 0.0) or self.process_noise == float("inf"):
            raise ConfigError(f"process_noise must be a finite number >= 0, got {self.process_noise!r}")
        if not self.splits:
            raise ConfigError("at least one split is required")
        names = [s.name for s in self.splits]
        if len(set(names)) != len(names):
            raise ConfigError(f"split names must be distinct, got {names}")
        for spec in self.splits:
            spec.validate_fields()
        # Every split that cannot be stratified in one message (a new task list breaks them all).
        unstratified = [problem for spec in self.splits if (problem := spec.stratification_problem(len(self.tasks)))]
        if unstratified:
            raise ConfigError(("split " if len(unstratified) == 1 else "splits ") + "; ".join(unstratified))
        for key in ("steps", "process_noise"):
            if key in self.pointmass:
                raise ConfigError(f"pointmass override {key!r} duplicates the DataConfig field; set {key} directly")
        for key, value in self.pointmass.items():
            if not _all_finite(value):  # NaN / inf would simulate everything, then fail writing the manifest
                raise ConfigError(f"pointmass override {key!r} must be finite, got {value!r}")
        return self

    def split(self, name: str) -> SplitSpec:
        """The SplitSpec called `name` (ConfigError if absent)."""
        for spec in self.splits:
            if spec.name == name:
                return spec
        raise ConfigError(f"no split named {name!r} in this config (have {', '.join(s.name for s in self.splits)})")

    def episodes_per_group(self, name: str) -> int:
        """Episodes per (task, N) stratum of split `name`."""
        return _episodes_per_group(self.split(name), len(self.tasks))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists); inverse of from_dict."""
        return {
            "seed": self.seed,
            "world": self.world,
            "tasks": list(self.tasks),
            "steps": self.steps,
            "process_noise": float(self.process_noise),
            "splits": [
                {"name": s.name, "graph": s.graph, "sizes": list(s.sizes), "episodes": s.episodes}
                for s in self.splits
            ],
            "pointmass": {k: _jsonable(v) for k, v in sorted(self.pointmass.items())},
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "DataConfig":
        """Build and validate a config from a dict; unknown keys are a ConfigError. A recorded
        config without a world (written before worlds were named) is world v1's."""
        kwargs: dict[str, Any] = checked_fields(cls, data, error=ConfigError)
        kwargs.setdefault("world", LEGACY_WORLD)
        for key in ("tasks", "splits"):
            if key in kwargs and not isinstance(kwargs[key], (list, tuple)):
                raise ConfigError(f"{key} must be a list, got {type(kwargs[key]).__name__}")
        if "tasks" in kwargs:
            kwargs["tasks"] = tuple(kwargs["tasks"])
            if not all(isinstance(t, str) for t in kwargs["tasks"]):
                raise ConfigError(f"tasks must be names, got {list(kwargs['tasks'])}")
        if "splits" in kwargs:
            kwargs["splits"] = tuple(_split_from_dict(s) for s in kwargs["splits"])
        if "pointmass" in kwargs:
            if not isinstance(kwargs["pointmass"], Mapping):
                raise ConfigError("pointmass must be a mapping of PointMassConfig field -> value")
            kwargs["pointmass"] = dict(kwargs["pointmass"])
        return cls(**kwargs).validate()


def _split_from_dict(data: Any) -> SplitSpec:
    if isinstance(data, SplitSpec):
        return data
    data = checked_fields(SplitSpec, data, what="split", error=ConfigError)
    missing = sorted({f.name for f in dataclasses.fields(SplitSpec)} - set(data))
    if missing:
        raise ConfigError(f"split is missing key(s): {', '.join(missing)}")
    if not isinstance(data["sizes"], (list, tuple)):
        raise ConfigError(f"split sizes must be a list, got {data['sizes']!r}")
    return SplitSpec(name=data["name"], graph=data["graph"], sizes=tuple(data["sizes"]), episodes=data["episodes"])


def _all_finite(value: Any) -> bool:
    """False if ``value`` is, or (in a list / tuple) holds, a NaN or infinite number."""
    if isinstance(value, (list, tuple)):
        return all(_all_finite(v) for v in value)
    if isinstance(value, float):
        return math.isfinite(value)
    return True


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    return value


def paper() -> DataConfig:
    """The paper's label-efficiency family: 267 episodes of 200 frames, in the default world (v2)."""
    return DataConfig().validate()


def paper_v1() -> DataConfig:
    """The paper's family in world v1, the data of the first replication (results/replication/)."""
    return DataConfig(world="v1").validate()


def smoke() -> DataConfig:
    """A tiny family for tests: every split present, small N, 40-frame episodes."""
    return DataConfig(
        steps=40,  # >= 20 so 16-frame windows with horizon 4 exist (21 windows per episode)
        splits=(
            SplitSpec("train", "small_world", (6, 8), 12),
            SplitSpec("model_selection", "small_world", (6, 8), 6),
            SplitSpec("id_test", "small_world", (6, 8), 6),
            SplitSpec("ring", "ring", (6, 8), 6),
            SplitSpec("mutual_knn", "mutual_knn", (6, 8), 6),
            SplitSpec("size_ood", "small_world", (12, 16), 6),
        ),
    ).validate()


PRESETS = {"paper": paper, "paper-v1": paper_v1, "smoke": smoke}


def preset_of(config: Mapping[str, Any]) -> str | None:
    """The preset whose config a dataset's recorded ``config`` (manifest.json) is, seed aside; None
    for a config with other overrides (what a hint like "pass --preset smoke" is built on)."""
    try:
        recorded = DataConfig.from_dict(config).to_dict()
    except (ConfigError, TypeError):
        return None
    for name, make in PRESETS.items():
        if {**make().to_dict(), "seed": recorded["seed"]} == recorded:
            return name
    return None


def preset(name: str) -> DataConfig:
    """The preset config called `name` (ConfigError if unknown)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ConfigError(f"unknown preset {name!r} (expected one of {', '.join(PRESETS)})") from None
