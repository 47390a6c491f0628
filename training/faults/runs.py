"""The matrix's ``swarm-run`` invocations and the episode rows read back from their summaries.

``training`` does not import ``swarm_runtime``: every run is a ``python -m swarm_runtime.run_cli``
child process (the real multi-process runtime), and its flags are checked up front by one child
that resolves them with swarm-run's own parser (``preflight``).
"""
from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from training.faults.settings import FaultsConfig

RUN_MODULE = "swarm_runtime.run_cli"
SUMMARY = "summary.json"
STOP_GRACE_S = 60.0  # how long an interrupted swarm-run may take to stop its processes
RECORD_MODE = "summary"  # the episode arrays stay (small); predictions.msgpack is deleted


@dataclass(frozen=True)
class Cell:
    """One run of the matrix: a controller (and outer seed, for a planner) in one (size, condition)."""

    controller: str
    seed: int | None
    robots: int
    condition: str

    @property
    def name(self) -> str:
        who = self.controller if self.seed is None else f"{self.controller}-seed{self.seed}"
        return f"n{self.robots}-{self.condition}/{who}"


def matrix_cells(cfg: FaultsConfig, seeds: list[int]) -> list[Cell]:
    """Every run of the matrix, in run order (size, condition, controller, seed)."""
    cells = []
    for n in cfg.robots:
        for condition in cfg.conditions:
            for controller in cfg.controllers:
                planner = controller in cfg.planning_controllers
                cells.extend(Cell(controller, s if planner else None, n, condition) for s in (seeds if planner else [None]))
    return cells


def run_argv(cfg: FaultsConfig, cell: Cell, world: str, out: Path, planner: Path | None,
             episodes: int | None = None, record: str = RECORD_MODE) -> list[str]:
    """The swarm-run flags of ``cell`` (without the interpreter)."""
    argv = ["--robots", str(cell.robots), "--faults", cell.condition, "--controller", cell.controller,
            "--episodes", str(episodes or cfg.episodes), "--steps", str(cfg.steps), "--seed", str(cfg.seed),
            "--clock", cfg.clock, "--world", world, "--record", record, "--out", str(out), "-q"]
    for item in cfg.run_items(cell.condition):
        argv += ["--set", item]
    if planner is not None:
        argv += ["--agent", str(planner)]
    return argv


_PREFLIGHT = """
import json, sys
from swarm_runtime.run_flags import build_parser, config_from_args
from swarm_common.cli import UsageError
for name, argv in json.loads(sys.stdin.read()):
    try:
        config_from_args(build_parser().parse_args(argv))
    except (UsageError, ValueError) as exc:
        print(f"the swarm-run flags of {name}: {exc}".replace(chr(10), ' '))
        sys.exit(2)
"""


def preflight(runs: dict[str, list[str]]) -> str | None:
    """Resolve every run's swarm-run flags (name -> flags) with swarm-run's parser; the first
    refusal (one line) or None."""
    proc = subprocess.run([sys.executable, "-c", _PREFLIGHT], input=json.dumps(list(runs.items())), capture_output=True,
                          text=True, check=False)
    if proc.returncode == 0:
        return None
    lines = (proc.stdout.strip() or proc.stderr.strip() or "swarm-run refused the flags").splitlines()
    return lines[-1]


def finished_summary(folder: Path, episodes: int) -> dict | None:
    """The run's summary when it finished every episode repeatably, else None."""
    try:
        summary = json.loads((folder / SUMMARY).read_text())
    except (OSError, ValueError):
        return None
    if summary.get("episodes_completed") != episodes or len(summary.get("episodes", [])) != episodes:
        return None
    return summary


def fly(argv: list[str], folder: Path, log: Path) -> int:
    """Run swarm-run into a fresh ``folder`` (an unfinished earlier one is removed first); its
    output goes to ``log``. Returns the exit code."""
    if folder.exists():
        shutil.rmtree(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as handle:
        proc = subprocess.Popen([sys.executable, "-m", RUN_MODULE, *argv], stdout=handle, stderr=subprocess.STDOUT)
        try:
            return proc.wait()
        except KeyboardInterrupt:  # swarm-run stops its router, server and robots on SIGINT: let it
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=STOP_GRACE_S)
            raise


def episode_rows(cell: Cell, summary: dict) -> list[dict]:
    """One row per episode: the cell's keys and the episode's outcomes."""
    rows = []
    for ep in summary["episodes"]:
        agreement = ep.get("decision_agreement") or {}
        rows.append({"controller": cell.controller, "seed": cell.seed, "robots": cell.robots,
                     "condition": cell.condition, "episode": int(ep["episode"]),
                     "utility": ep["utility"], "task_score": ep["task_score"], "connectivity": ep["connectivity"],
                     "collision_fraction": ep["collision_fraction"], "collision_frames": ep["collision_frames"],
                     "near_collision_frames": ep["near_collision_frames"],
                     "all_agree": agreement.get("all_agree"),
                     "pairwise_disagreement": agreement.get("pairwise_disagreement")})
    return rows


__all__ = ["Cell", "episode_rows", "finished_summary", "fly", "matrix_cells", "preflight", "run_argv"]
