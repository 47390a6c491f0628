"""``swarm-experiment faults``: the closed-loop fault matrix through the multi-process runtime, resumable.

    cohort (stage-1 runs per seed and method)  ->  planners (``swarm-train planner``, one per seed
    and method)  ->  swarm-run per (size, condition, controller, seed)  ->  paired study  ->  report

Layout: ``ROOT/cohort`` (a label-efficiency experiment trained here unless ``--cohort`` names one),
``ROOT/planner_branches`` (the planner preset's branches, shared by every planner),
``ROOT/planners/<method>-seed<S>`` (planner.pt + manifest.json), ``ROOT/runs/n<N>-<condition>/
<controller>[-seed<S>]`` (a swarm-run folder; its summary.json marks it finished),
``ROOT/trajectories/<controller>`` (the trajectory runs, ``--record full``), ``ROOT/report``,
``ROOT/experiment.json`` (the settings; a rerun with others is refused) and ``ROOT/timings.jsonl``.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from swarm_common.cli import UsageError
from training.config import ConfigError
from training.faults.report import write_faults_report
from training.faults.runs import Cell, episode_rows, finished_summary, fly, matrix_cells, preflight, run_argv
from training.faults.settings import FaultsConfig, faults_config
from training.cohort import check_cohort, cohort_world, lock_settings
from training.faults.study import faults_study
from training.label_efficiency import PROG, LabelEfficiencyRequest, label_efficiency, run_dir

PLANNER_FILES = ("planner.pt", "manifest.json")
TRAJECTORY_EPISODES = 1


@dataclass(frozen=True)
class FaultsRequest:
    """One ``swarm-experiment faults`` invocation."""

    seeds: int
    out: str
    preset: str = "paper"
    seed_offset: int = 0
    cohort: str | None = None
    jobs: int = 1
    faults_set: tuple[str, ...] = ()  # KEY=VALUE overrides of FaultsConfig
    progress: bool = True
    step_flags: tuple[str, ...] = ()


def _append_timing(root: Path, step: str, seconds: float) -> None:
    with open(root / "timings.jsonl", "a") as handle:
        handle.write(json.dumps({"step": step, "seconds": round(seconds, 2)}) + "\n")


def planner_dir(root: Path, method: str, seed: int) -> Path:
    return root / "planners" / f"{method}-seed{seed}"


def _planner_done(folder: Path) -> bool:
    return all((folder / name).is_file() for name in PLANNER_FILES)


def _planner_argv(cohort: Path, root: Path, preset: str, method: str, seed: int, threads: int,
                  step_flags: tuple[str, ...]) -> list[str]:
    return ["planner", "--preset", preset, "--stage1", str(run_dir(cohort, method, seed)), "--method", method,
            "--seed", str(seed), "--out", str(planner_dir(root, method, seed)),
            "--branches", str(root / "planner_branches"), "--threads", str(threads), *step_flags]


def _planner_branch_config(preset: str, world: str):
    """The planner preset's branch config; its world must be the cohort's."""
    from training.data.branch_config import branch_preset
    from training.planner.train import BRANCH_PRESET_OF

    cfg = branch_preset(BRANCH_PRESET_OF[preset])
    if cfg.world != world:
        raise UsageError(f"{PROG}: error: the cohort lives in world {world}, preset {preset!r} plans in world "
                         f"{cfg.world}; use the preset of the cohort's world (paper-v1 for v1)")
    return cfg


def _planner_branches(root: Path, preset: str, world: str, say: Callable[[str], None]) -> None:
    """The planner preset's branch dataset, made once for every planner."""
    from training.data.branch_writer import write_branch_dataset

    folder = root / "planner_branches"
    cfg = _planner_branch_config(preset, world)
    if not (folder / "manifest.json").is_file():
        say(f"planner branches: generating {folder} (world {world})")
        write_branch_dataset(cfg, folder, force=folder.exists())


def _train_planners(args: FaultsRequest, cohort: Path, root: Path, wanted: list[tuple[str, int]],
                    say: Callable[[str], None]) -> None:
    """Train every unfinished planner: in this process (--jobs 1) or as child processes side by side."""
    from training.cli_train import main as train_main

    todo = [(m, s) for m, s in wanted if not _planner_done(planner_dir(root, m, s))]
    for m, s in wanted:
        if (m, s) not in todo:
            say(f"planner {m} seed {s}: done earlier, skipped")
    if not todo:
        return
    jobs = max(1, min(args.jobs, len(todo)))
    threads = max(1, (os.cpu_count() or 1) // jobs)

    def one(item: tuple[str, int]) -> None:
        method, seed = item
        start = time.perf_counter()
        say(f"planner {method} seed {seed}: training")
        argv = _planner_argv(cohort, root, args.preset, method, seed, threads, args.step_flags)
        if jobs == 1:
            code = train_main(argv)
        else:
            code = subprocess.run([sys.executable, "-m", "training.cli_train", *argv], check=False).returncode
        if code != 0:
            raise UsageError(f"{PROG}: error: swarm-train {' '.join(argv)} failed (exit {code})")
        _append_timing(root, f"planner {method}-seed{seed}", time.perf_counter() - start)

    if jobs == 1:
        for item in todo:
            one(item)
    else:
        with ThreadPoolExecutor(jobs) as pool:
            list(pool.map(one, todo))


def _fly_cell(cfg: FaultsConfig, root: Path, cell: Cell, world: str, folder: Path, episodes: int,
              record: str, say: Callable[[str], None], label: str) -> dict:
    """The cell's finished summary: read back, or flown now."""
    summary = finished_summary(folder, episodes)
    if summary is not None:
        say(f"{label} {cell.name}: done earlier, skipped")
        return summary
    planner = planner_dir(root, cell.controller, cell.seed) if cell.seed is not None else None
    argv = run_argv(cfg, cell, world, folder, planner, episodes=episodes, record=record)
    start = time.perf_counter()
    log = folder.parent / f"{folder.name}.log"
    code = fly(argv, folder, log)
    summary = finished_summary(folder, episodes)
    if code != 0 or summary is None:
        tail = log.read_text().strip().splitlines()[-1:] if log.is_file() else []
        raise UsageError(f"{PROG}: error: swarm-run {cell.name} failed (exit {code}): "
                         f"{tail[0] if tail else 'no output'} (log {log})")
    seconds = time.perf_counter() - start
    _append_timing(root, f"run {folder.relative_to(root)}", seconds)
    say(f"{label} {cell.name}: utility {sum(e['utility'] for e in summary['episodes']) / episodes:+.4f} "
        f"({seconds:.0f} s{'' if summary.get('repeatable') else ', NOT repeatable'})")
    return summary


def faults_experiment(args: FaultsRequest, say: Callable[[str], None], meta: dict | None = None) -> int:
    """Run (or resume) the fault matrix and its report; returns 0 or raises UsageError."""
    if args.seeds < 2:
        raise UsageError(f"{PROG}: error: the paired study needs --seeds >= 2, got {args.seeds}")
    if args.seed_offset < 0 or args.jobs < 1:
        raise UsageError(f"{PROG}: error: --seed-offset must be >= 0 and --jobs >= 1")
    try:
        cfg = faults_config(args.preset, args.faults_set)
    except ConfigError as exc:
        raise UsageError(f"{PROG}: error: {exc}") from None
    root = Path(args.out)
    seeds = list(range(args.seed_offset, args.seed_offset + args.seeds))
    cohort = Path(args.cohort) if args.cohort else root / "cohort"
    cells = matrix_cells(cfg, seeds)
    trajectory = [Cell(c, seeds[0] if c in cfg.planning_controllers else None, cfg.trajectory_robots,
                       cfg.trajectory_cell_condition) for c in cfg.controllers] if cfg.trajectory else []
    problem = preflight({c.name: run_argv(cfg, c, "v2", root / "preflight", None) for c in [*cells, *trajectory]})
    if problem:
        raise UsageError(f"{PROG}: error: {problem}")
    lock_settings(root, {"experiment": "faults", "preset": args.preset, "cohort": str(cohort),
                          "faults": cfg.to_dict()})
    wanted = [(m, s) for s in seeds for m in cfg.planning_controllers]
    if args.cohort is None and not all(_planner_done(planner_dir(root, m, s)) for m, s in wanted):
        say(f"cohort: {cohort} (label-efficiency, preset {args.preset}, stage 1 only)")
        label_efficiency(LabelEfficiencyRequest(seeds=args.seeds, out=str(cohort), preset=args.preset,
                                                seed_offset=args.seed_offset, progress=args.progress,
                                                step_flags=args.step_flags, evaluate=False), say)
    world = cohort_world(cohort)
    _planner_branch_config(args.preset, world)
    if not all(_planner_done(planner_dir(root, m, s)) for m, s in wanted):
        check_cohort(cohort, seeds)
        _planner_branches(root, args.preset, world, say)
        _train_planners(args, cohort, root, wanted, say)
    rows, unrepeatable = [], []
    for i, cell in enumerate(cells, start=1):
        summary = _fly_cell(cfg, root, cell, world, root / "runs" / cell.name, cfg.episodes, "summary", say,
                            f"[{i}/{len(cells)}]")
        rows.extend(episode_rows(cell, summary))
        if not summary.get("repeatable"):
            unrepeatable.append(cell.name)
    trajectories = {}
    for cell in trajectory:
        folder = root / "trajectories" / cell.controller
        _fly_cell(cfg, root, cell, world, folder, TRAJECTORY_EPISODES, "full", say, "[trajectory]")
        trajectories[cell.controller] = folder
    comparators = [c for c in cfg.controllers if c != "cs-jepa"]
    try:
        study = faults_study(rows, seeds, comparators, n_resamples=cfg.n_resamples, seed=cfg.stats_seed)
    except ValueError as exc:
        raise UsageError(f"{PROG}: error: {exc}") from None
    report_meta = {"preset": args.preset, "cohort": str(cohort), "world": world, "seeds": seeds,
                   "faults_config": cfg.to_dict(), "runs": len(cells), "unrepeatable_runs": unrepeatable,
                   **(meta or {})}
    files = write_faults_report(study, rows, root / "report", report_meta, trajectories)
    say(f"report: {', '.join(str(p) for p in files.values())}")
    return 0
