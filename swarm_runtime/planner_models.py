"""The learned planners `swarm-run --controller cs-jepa | future-recon` flies: where they are
found and what a run checks before any process starts.

A planner is a folder holding ``planner.pt`` (``agents.planner.Planner``, written by
``swarm-train planner ... --out DIR``) and its ``manifest.json``. Without ``--agent`` a run flies
the model shipped for its method as package data, ``swarm_runtime/models/<method>/planner.pt``;
``--agent DIR`` (or the ``planner.pt`` inside it) flies any trained agent + planner pair.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from swarm_runtime.wire_spec import WireSpec

PLANNER_FILE = "planner.pt"
MODELS_FOLDER = "models"
"""Package data folder of the shipped planners: ``swarm_runtime/models/<method>/planner.pt``."""


def make_hint(method: str) -> str:
    return (f"make one with `swarm-train planner --stage1 RUN --method {method} --out DIR` "
            f"and pass --agent DIR")


def shipped_planner_path(method: str) -> Path:
    """Where the planner shipped for ``method`` lives (it may be missing)."""
    return Path(str(resources.files("swarm_runtime").joinpath(MODELS_FOLDER, method, PLANNER_FILE)))


def planner_path(method: str, agent: str | None) -> Path:
    """The planner.pt a run of ``--controller method`` flies; ValueError (one line) if there is none."""
    if agent is None:
        path = shipped_planner_path(method)
        if not path.is_file():
            raise ValueError(f"--controller {method}: no trained {method} planner ships with this installation "
                             f"(no {path}); {make_hint(method)}, or fly --controller nominal")
        return path
    path = Path(agent)
    if path.is_dir():
        path = path / PLANNER_FILE
        if not path.is_file():
            raise ValueError(f"--agent {agent}: the folder holds no {PLANNER_FILE}; --controller {method} "
                             f"needs a planner: {make_hint(method)}")
    elif not path.is_file():
        raise ValueError(f"--agent {agent}: no such file or folder")
    return path


@dataclass
class RunPlanner:
    """A loaded, checked planner: the model, its plan grid and its replanning period (model steps)."""

    planner: object  # agents.planner.Planner
    grid: object  # physics_server.branches.PlanGrid
    replan_every: int
    meta: dict


def load_run_planner(path: Path, wire: WireSpec, method: str) -> RunPlanner:
    """Load ``path`` and check it against the run: CheckpointError (a missing, corrupt or wrong
    kind of file) or ValueError (widths that differ from the run's messages, another plan grid
    than ``PlanGrid``'s, a planner of another method than ``method``, a bad replanning period), each
    one line naming the file and the fix."""
    from agents.planner import Planner
    from physics_server.branches import PlanGrid

    planner = Planner.load(path)
    meta = planner.meta
    mismatches = wire.mismatches(WireSpec.from_agent_config(planner.agent.cfg))
    if mismatches:
        raise ValueError(f"{path}: the planner's agent widths do not match the run's messages (agent != run): "
                         f"{', '.join(mismatches)}; {make_hint(method)}")
    runtime_grid = PlanGrid()
    try:
        grid = PlanGrid.from_dict(meta["grid"]) if isinstance(meta["grid"], dict) else None
    except (TypeError, ValueError):
        grid = None
    if grid is None or grid.levels().shape != runtime_grid.levels().shape or \
            (grid.levels() != runtime_grid.levels()).any() or planner.n_plans != runtime_grid.n_plans:
        raise ValueError(f"{path}: the planner's plan grid is not the runtime's {runtime_grid.n_plans} plans "
                         f"(PlanGrid: cohesion x cruise levels {list(runtime_grid.cohesion_levels)}); "
                         f"it scores {planner.n_plans} plans; {make_hint(method)}")
    trained_for = meta.get("method", method)  # planners written before the field existed: trusted
    if trained_for != method:
        raise ValueError(f"{path} is a {trained_for} planner, not a {method} one: fly it with --controller "
                         f"{trained_for}, or {make_hint(method)}")
    replan_every = meta["replan_every"]
    if not isinstance(replan_every, int) or isinstance(replan_every, bool) or replan_every < 1:
        raise ValueError(f"{path}: replan_every={replan_every!r} in its meta is not a positive number of "
                         f"model steps; {make_hint(method)}")
    planner.eval()
    return RunPlanner(planner, grid, replan_every, meta)

