"""``swarm-train planner``: resolve the run, its stage-0 checkpoint and the branches, then train."""
from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path

from swarm_common.cli import UsageError

PROG = "swarm-train"


def _fail(message: str) -> UsageError:
    return UsageError(f"{PROG}: error: {message}")


def _stage0_of(run: Path, recorded: dict, given: str | None) -> Path:
    """The stage-0 checkpoint of a run: --stage0, else the path its config names, else the cohort's;
    whichever it is, its sha256 must be the one the run recorded."""
    from training.checkpointing import file_sha256

    candidates = [Path(given)] if given else [Path(recorded.get("stage0", "")), run.parent.parent / "stage0" / "stage0.pt"]
    for path in candidates:
        if path.is_file():
            want = recorded.get("stage0_sha256")
            if want and file_sha256(path) != want:
                raise _fail(f"{path} is not the stage-0 checkpoint {run} was trained on (sha256 differs)")
            return path
    raise _fail(f"cannot find the stage-0 checkpoint of {run} (tried {', '.join(map(str, candidates))}); pass --stage0")


def _command(args: argparse.Namespace) -> str:
    """The command line that makes this planner (recorded in its manifest)."""
    parts = ["swarm-train", "planner", "--preset", args.preset, "--stage1", args.stage1, "--method", args.method,
             "--seed", str(args.seed), "--out", args.out]
    parts += [p for a in args.overrides for p in ("--set", f"{a.key}={a.value}")]
    return " ".join(shlex.quote(p) for p in parts)


def run_planner(args: argparse.Namespace) -> int:
    import torch

    from training.config import ConfigError
    from training.data.branch_config import branch_preset
    from training.data.branch_reader import BranchDatasetError, open_branch_dataset
    from training.data.branch_writer import write_branch_dataset
    from training.planner.train import BRANCH_PRESET_OF, planner_preset, train_planner

    if not 1 <= args.threads <= 256:
        raise _fail(f"--threads must be 1..256, got {args.threads}")
    torch.set_num_threads(args.threads)
    run, out = Path(args.stage1), Path(args.out)
    try:
        recorded = json.loads((run / "config.json").read_text())
    except (OSError, ValueError):
        raise _fail(f"{run} is not a stage-1 run folder (no readable config.json)") from None
    method = recorded.get("config", {}).get("method")
    if method != args.method:
        raise _fail(f"{run} was trained with method {method!r}, not {args.method!r}")
    if not (run / "deploy.pt").is_file():
        raise _fail(f"{run} has no deploy.pt (an unfinished stage-1 run: rerun swarm-train stage1 on it)")
    stage0 = _stage0_of(run, recorded, args.stage0)
    try:
        cfg = planner_preset(args.preset).with_overrides([f"{a.key}={a.value}" for a in args.overrides])
        if any(a.key in ("method", "seed") for a in args.overrides):
            raise ConfigError("method and seed are flags (--method, --seed), not --set keys")
        cfg = cfg.replace(method=args.method, seed=args.seed)
        branch_dir = Path(args.branches) if args.branches else out / "branches"
        if not (branch_dir / "manifest.json").is_file():
            if args.branches:
                raise _fail(f"{branch_dir} is not a branch dataset (no manifest.json)")
            write_branch_dataset(branch_preset(BRANCH_PRESET_OF[args.preset]), branch_dir, force=branch_dir.exists())
        branches = open_branch_dataset(branch_dir)
        summary = train_planner(cfg, run, stage0, branches, out,
                                command=_command(args))
    except (ConfigError, BranchDatasetError) as exc:
        raise _fail(str(exc)) from None
    test = summary["test"]["overall"]
    print(f"planner {args.method} seed {args.seed}: test top-1 {test['top1']:.3f}, regret {test['regret']:.5f}, "
          f"within-list Pearson {test['pearson']:.3f} -> {out / 'planner.pt'}")
    return 0
