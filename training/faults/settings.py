"""Settings of ``swarm-experiment faults``: the closed-loop matrix and its presets.

The matrix is swarm sizes x fault conditions x controllers (x outer seeds for the planning
controllers), each cell one ``swarm-run`` of ``episodes`` episodes on the lockstep clock. Every run
has the same world seed, so a cell's episodes and fault draws are the same for every controller
and every outer seed.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from training.config import MAX_SEED, ConfigError, _Base

PLANNING_CONTROLLERS = ("cs-jepa", "future-recon")
"""Controllers that fly an outer seed's planner (``swarm-train planner``); others fly a fixed law."""
FIXED_CONTROLLERS = ("nominal",)
CLOCKS = ("lockstep", "realtime")


@dataclass(frozen=True)
class FaultsConfig(_Base):
    """The matrix and its statistics.

    robots / conditions / controllers: the matrix axes (conditions are ``swarm-run --faults``
    presets); episodes, steps: per run; seed: the world seed of every run (episode layouts, targets,
    fault draws); run_set: extra ``swarm-run --set`` items, ``KEY=VALUE`` for every run or
    ``CONDITION:KEY=VALUE`` for one condition's runs (``loss:fault.loss_prob=0.3``,
    ``combined:fault.burst=true``); trajectory_*: the cell whose episode 0 is flown once more per
    controller with ``--record full`` for the trajectory pictures (trajectory=false: none).
    """

    stage: ClassVar[str] = "faults"
    robots: tuple[int, ...] = (8, 16)
    conditions: tuple[str, ...] = ("clean", "loss", "delay", "combined")
    controllers: tuple[str, ...] = ("cs-jepa", "future-recon", "nominal")
    episodes: int = 4
    steps: int = 200  # the runtime's default episode length (20 s)
    seed: int = 0
    clock: str = "lockstep"
    run_set: tuple[str, ...] = ()
    trajectory: bool = True
    trajectory_robots: int = 16
    trajectory_condition: str = ""  # "": the last of the conditions (combined)
    n_resamples: int = 100_000
    stats_seed: int = 0

    def validate(self) -> None:
        if not self.robots or any(n < 2 for n in self.robots) or len(set(self.robots)) != len(self.robots):
            raise ConfigError(f"robots must be distinct swarm sizes >= 2, got {list(self.robots)}")
        if not self.conditions or len(set(self.conditions)) != len(self.conditions):
            raise ConfigError(f"conditions must be distinct fault presets, got {list(self.conditions)}")
        known = (*PLANNING_CONTROLLERS, *FIXED_CONTROLLERS)
        unknown = [c for c in self.controllers if c not in known]
        if unknown or len(set(self.controllers)) != len(self.controllers):
            raise ConfigError(f"controllers must be distinct names among {', '.join(known)}, got {list(self.controllers)}")
        if "cs-jepa" not in self.controllers or len(self.controllers) < 2:
            raise ConfigError("controllers must hold cs-jepa and at least one comparator (the study pairs them)")
        if not 1 <= self.episodes <= 1000 or not 1 <= self.steps <= 100_000:
            raise ConfigError(f"episodes must lie in 1..1000 and steps in 1..100000, got {self.episodes}, {self.steps}")
        if not 0 <= self.seed <= MAX_SEED or not 0 <= self.stats_seed <= MAX_SEED:
            raise ConfigError(f"seed and stats_seed must lie in 0..{MAX_SEED}")
        if self.clock not in CLOCKS:
            raise ConfigError(f"clock must be one of {', '.join(CLOCKS)}, got {self.clock!r}")
        if self.n_resamples < 1000:
            raise ConfigError(f"n_resamples must be >= 1000, got {self.n_resamples}")
        for item in self.run_set:
            scope, key = condition_item(item)
            if scope is not None and scope not in self.conditions:
                raise ConfigError(f"run_set item {item!r}: {scope!r} is not one of the conditions "
                                  f"({', '.join(self.conditions)})")
            if key.partition("=")[0].strip() in RUN_KEYS_SET_BY_EXPERIMENT:
                raise ConfigError(f"run_set item {item!r}: {key.partition('=')[0]} is set by the experiment "
                                  f"(use the experiment's own key)")
        if self.trajectory and self.trajectory_condition and self.trajectory_condition not in self.conditions:
            raise ConfigError(f"trajectory_condition {self.trajectory_condition!r} is not one of the conditions")
        if self.trajectory and self.trajectory_robots < 2:
            raise ConfigError(f"trajectory_robots must be >= 2, got {self.trajectory_robots}")

    @property
    def trajectory_cell_condition(self) -> str:
        """The condition of the trajectory runs."""
        return self.trajectory_condition or self.conditions[-1]

    @property
    def fixed_controllers(self) -> tuple[str, ...]:
        return tuple(c for c in self.controllers if c in FIXED_CONTROLLERS)

    @property
    def planning_controllers(self) -> tuple[str, ...]:
        return tuple(c for c in self.controllers if c in PLANNING_CONTROLLERS)

    def run_items(self, condition: str) -> list[str]:
        """The ``swarm-run --set`` items of ``run_set`` that apply to ``condition``'s runs."""
        items = []
        for item in self.run_set:
            scope, key = condition_item(item)
            if scope is None or scope == condition:
                items.append(key)
        return items


RUN_KEYS_SET_BY_EXPERIMENT = ("robots", "faults", "controller", "episodes", "steps", "seed", "clock", "agent",
                              "record", "world")


def condition_item(item: str) -> tuple[str | None, str]:
    """``"loss:fault.loss_prob=0.3"`` -> ("loss", "fault.loss_prob=0.3"); no prefix -> (None, item)."""
    key, sep, _ = item.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"run_set item {item!r}: expected KEY=VALUE or CONDITION:KEY=VALUE")
    scope, colon, rest = item.partition(":")
    if colon and "=" not in scope:
        return scope.strip(), rest
    return None, item


PRESETS: dict[str, dict] = {
    "paper": {},
    "paper-v1": {},
    "smoke": {"robots": (5, 6), "steps": 12, "episodes": 1, "trajectory_robots": 5, "n_resamples": 1000},
}
"""``--preset``: paper / paper-v1 (the matrix of the paper; the cohort's world decides which) and
smoke (a test-sized matrix)."""


def faults_config(preset: str, assignments: tuple[str, ...] = ()) -> FaultsConfig:
    """The preset, then the ``--set KEY=VALUE`` overrides."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r} (expected one of {', '.join(PRESETS)})")
    return FaultsConfig().replace(**PRESETS[preset]).with_overrides(list(assignments))


__all__ = ["FIXED_CONTROLLERS", "PLANNING_CONTROLLERS", "PRESETS", "FaultsConfig", "condition_item", "faults_config"]
