"""``swarm-experiment value``: action-conditioned value estimation over outer seeds, resumable.

    cohort (data, stage 0, stage-1 runs per seed and method)  ->  branches  ->
    per (seed, method): condition the frozen agent on plans, fit the ridge readout of u, predict the
    test branches  ->  paired study  ->  table + figure

Layout: ``ROOT/cohort`` (a label-efficiency experiment, trained here unless ``--cohort`` names an
existing one), ``ROOT/branches`` (``swarm-data branches``), ``ROOT/runs/<method>-seed<S>``
(``config.json``, ``log.jsonl``, ``conditioned.pt``, ``test_rows.npz``, ``endpoints.json``: written
last, so a run with it is finished; it also holds the endpoints of the same readout on the
unconditioned prediction and the plan, a reference for what conditioning adds), ``ROOT/report`` and ``ROOT/experiment.json`` (the settings the
artefacts were made with; a rerun with others is refused). The branches live in the cohort's world.
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from agents import ActionConditionedAgent, Agent
from agents.encoder import LocalEncoder
from swarm_common.atomic import atomic_write_text
from swarm_common.cli import UsageError
from training.checkpointing import atomic_save
from training.config import ConfigError, METHODS
from training.data.branch_config import BranchDataConfig, branch_preset
from training.data.branch_reader import open_branch_dataset
from training.data.branch_writer import write_branch_dataset
from training.cohort import check_cohort, cohort_world, lock_settings
from training.label_efficiency import PROG, LabelEfficiencyRequest, label_efficiency, run_dir
from training.stage1 import load_stage0
from training.value.branch_tensors import split_tensors
from training.value.conditioning import ValueConfig, train_conditioning
from training.value.endpoints import ValueRows, value_endpoints
from training.value.readout import fit_readout, predict_rows
from training.value.report import write_value_report
from training.value.study import value_study

VALUE_PRESETS = {"paper": {}, "paper-v1": {}, "smoke": {"epochs": 2, "batch_size": 32}}


@dataclass(frozen=True)
class ValueRequest:
    """One ``swarm-experiment value`` invocation."""

    seeds: int
    out: str
    preset: str = "paper"
    seed_offset: int = 0
    cohort: str | None = None  # an existing label-efficiency root; None: train one in ROOT/cohort
    value_set: tuple[str, ...] = ()  # KEY=VALUE overrides of every run's ValueConfig
    progress: bool = True
    step_flags: tuple[str, ...] = ()


def value_config(preset: str, method: str, seed: int, assignments: tuple[str, ...] = ()) -> ValueConfig:
    """The resolved config of one run: preset, then ``--set`` overrides, then method and seed."""
    if preset not in VALUE_PRESETS:
        raise ConfigError(f"unknown preset {preset!r} (expected one of {', '.join(VALUE_PRESETS)})")
    cfg = ValueConfig().replace(**VALUE_PRESETS[preset]).with_overrides(list(assignments))
    if any(item.partition("=")[0].strip() in ("method", "seed") for item in assignments):
        raise ConfigError("method and seed are set by the experiment (it runs both methods per seed)")
    return cfg.replace(method=method, seed=seed)


def _target_encoder(stage0_path: Path, agent: Agent) -> LocalEncoder:
    encoder = LocalEncoder(agent.cfg)
    encoder.load_state_dict(load_stage0(stage0_path)["state"]["target_encoder"])
    encoder.eval()
    return encoder


def run_one(cohort: Path, branches, cfg: ValueConfig, out: Path, scopes: dict) -> dict:
    """Condition, fit and test one (method, seed); writes the run folder, returns its endpoints."""
    torch.set_num_threads(1)
    agent = Agent.load(run_dir(cohort, cfg.method, cfg.seed) / "deploy.pt")
    target_encoder = _target_encoder(cohort / "stage0" / "stage0.pt", agent)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.json", json.dumps({"value": cfg.to_dict(), "branches": branches.sha256,
                                                       "cohort": str(cohort)}, indent=1) + "\n")
    start = time.perf_counter()
    train = split_tensors(agent, target_encoder, cfg.method, branches.split("train"), cfg.context, cfg.horizons)
    test = split_tensors(agent, target_encoder, cfg.method, branches.split("test"), cfg.context, cfg.horizons)
    # Reference: the same readout on the unconditioned prediction and the plan (plan encoder untrained, zero).
    plan_width = next(iter(train.values())).alphas.shape[1]
    reference = ActionConditionedAgent(agent, plan_width, seed=cfg.seed)
    fit_readout(reference, train, cfg.ridge_alpha)
    unconditioned = value_endpoints(ValueRows(**predict_rows(reference, test)), scopes)
    model = ActionConditionedAgent(agent, plan_width, seed=cfg.seed)
    log_rows: list[str] = []
    train_conditioning(model, train, cfg, log=lambda row: log_rows.append(json.dumps(row)))
    atomic_write_text(out / "log.jsonl", "\n".join(log_rows) + "\n")
    readout = fit_readout(model, train, cfg.ridge_alpha)
    rows = ValueRows(**predict_rows(model, test))
    rows.save(out / "test_rows.npz")
    atomic_save({"kind": "value-conditioned", "value_config": cfg.to_dict(), "agent_config": agent.cfg.to_dict(),
                 "plan_encoder": model.plan_encoder.state_dict(), "readout": model.readout.state_dict()},
                out / "conditioned.pt")
    endpoints = value_endpoints(rows, scopes)
    result = {"endpoints": endpoints, "unconditioned_endpoints": unconditioned, "readout": readout, "seconds": round(time.perf_counter() - start, 2)}
    atomic_write_text(out / "endpoints.json", json.dumps(result, indent=1) + "\n")
    return result


def value_experiment(args: ValueRequest, say: Callable[[str], None], meta: dict | None = None) -> int:
    """Run (or resume) the value study; returns 0 or raises UsageError."""
    if args.seeds < 2:
        raise UsageError(f"{PROG}: error: the paired study needs --seeds >= 2, got {args.seeds}")
    if args.seed_offset < 0:
        raise UsageError(f"{PROG}: error: --seed-offset must be >= 0, got {args.seed_offset}")
    root = Path(args.out)
    seeds = list(range(args.seed_offset, args.seed_offset + args.seeds))
    try:
        branch_cfg: BranchDataConfig = branch_preset(args.preset)
        configs = {(s, m): value_config(args.preset, m, s, args.value_set) for s in seeds for m in METHODS}
    except ConfigError as exc:
        raise UsageError(f"{PROG}: error: {exc}") from None
    cohort = Path(args.cohort) if args.cohort else root / "cohort"
    lock_settings(root, {"experiment": "value", "preset": args.preset, "cohort": str(cohort),
                          "value_overrides": sorted(args.value_set)})
    if args.cohort is None:
        say(f"cohort: {cohort} (label-efficiency, preset {args.preset}, stage 1 only)")
        label_efficiency(LabelEfficiencyRequest(seeds=args.seeds, out=str(cohort), preset=args.preset,
                                                seed_offset=args.seed_offset, progress=args.progress,
                                                step_flags=args.step_flags, evaluate=False), say)
    check_cohort(cohort, seeds)
    world = cohort_world(cohort)
    if world != branch_cfg.world:
        raise UsageError(f"{PROG}: error: the cohort {cohort} lives in world {world}, preset {args.preset!r} in "
                         f"world {branch_cfg.world}; use the preset of the cohort's world (paper-v1 for v1)")
    branch_dir = root / "branches"
    if not (branch_dir / "manifest.json").is_file():
        say(f"branches: generating {branch_dir} (world {world})")
        write_branch_dataset(branch_cfg, branch_dir, force=branch_dir.exists())
    branches = open_branch_dataset(branch_dir)
    wanted = branch_cfg if branch_cfg.steps is not None else dataclasses.replace(branch_cfg, steps=branches.config.steps)
    if branches.config != wanted:
        raise UsageError(f"{PROG}: error: {branch_dir} holds branches of another config; use another --out")
    scopes = {"overall": None, **{f"n{n}": n for n in branch_cfg.test.sizes}}
    endpoints: dict[int, dict[str, dict]] = {}
    total = len(configs)
    for i, ((seed, method), cfg) in enumerate(configs.items(), start=1):
        out = root / "runs" / f"{method}-seed{seed}"
        done = out / "endpoints.json"
        if done.is_file():
            result = json.loads(done.read_text())
            say(f"[{i}/{total}] {method} seed {seed}: done earlier, skipped")
        else:
            say(f"[{i}/{total}] {method} seed {seed}: running")
            result = run_one(cohort, branches, cfg, out, scopes)
            overall = result["endpoints"]["overall"]
            say(f"[{i}/{total}] {method} seed {seed}: value MSE {overall['mse']:.5f}, within-context Pearson "
                f"{overall['pearson']:.4f}, regret {overall['regret']:.5f} ({result['seconds']:.0f} s)")
        endpoints.setdefault(seed, {})[method] = result["endpoints"]
    study = value_study(endpoints)
    report_meta = {"preset": args.preset, "cohort": str(cohort), "world": world, "branches": branches.sha256,
                   "seeds": seeds, "value_config": configs[(seeds[0], METHODS[0])].replace(seed=0).to_dict(),
                   **(meta or {})}
    files = write_value_report(study, root / "report", report_meta)
    say(f"report: {', '.join(str(p) for p in files.values())}")
    return 0
