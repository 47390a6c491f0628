"""``swarm-train``: stage-0 pretraining, stage-1 CS-JEPA / Future-Recon training, ``describe``.

Usage::

    swarm-train stage0 --preset paper|paper-v1|smoke --data DIR --out RUN [--seed S] [--set KEY=VALUE ...]
    swarm-train stage1 --preset paper|smoke --data DIR --stage0 RUN/stage0.pt \\
                       --method cs-jepa|future-recon --seed S --out RUN [--set KEY=VALUE ...]
    swarm-train planner --preset paper|paper-v1|smoke --stage1 RUN --method cs-jepa|future-recon --seed S \\
                        --out DIR [--branches DIR] [--stage0 PT] [--set KEY=VALUE ...]
    swarm-train describe [CKPT]

``--threads T`` sets torch's intra-op thread count; stage 1 runs each training batch as T
data-parallel shards, one worker thread each (``training.data_parallel``). ``swarm-experiment
--jobs`` runs several stage-1 trainings side by side with one share of the cores each. Every config field can be overridden with ``--set`` (e.g. ``--set epochs=3 --set lr=1e-3``).
User errors (bad flag, unknown key, missing/incompatible checkpoint or dataset, a dataset whose
files or manifest were edited) print one line and exit 2; a diverged run (non-finite loss) stops
with one line and exit 1. Running a finished run again is a no-op that says so; an interrupted run resumes
from its last completed epoch.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Sequence

from swarm_common.cli import (OneLineParser, UsageError, add_set_option, add_verbosity_flags, configure_logging,
                              run_cli, verbosity)
from training.config import METHODS, PRESETS, ConfigError, preset

log = logging.getLogger("training.cli_train")  # not __name__: that is "__main__" under python -m


def build_parser() -> argparse.ArgumentParser:
    """The ``swarm-train`` argument parser (subcommands stage0, stage1, describe)."""
    parser = OneLineParser(prog="swarm-train", description="Train CS-JEPA / Future-Recon swarm agents.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser, metavar="COMMAND",
                                help="stage0, stage1, planner or describe (each has its own --help)")

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--preset", choices=PRESETS, default="paper",
                       help="config preset (paper-v1: stage 0's first schedule, 3 epochs, no early stop)")
        p.add_argument("--data", required=True, help="dataset folder written by swarm-data")
        p.add_argument("--out", required=True, help="run folder (created; resumed if it holds a run)")
        add_set_option(p, what="a field of the stage's config (an unknown key lists them all)", example="epochs=3")
        p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
        add_verbosity_flags(p)
        p.add_argument("--threads", type=int, default=0, metavar="T",
                       help="torch threads, 1..4 per CPU core (at most 256; default: torch's choice); stage 1 "
                            "runs each batch as T data-parallel shards; bitwise resume needs the same T")

    p0 = sub.add_parser("stage0", help="mean-target JEPA pretraining of the local encoder")
    common(p0)
    p0.add_argument("--seed", type=int, default=None, help="training seed, like --set seed=S (default: the preset's)")

    p1 = sub.add_parser("stage1", help="CS-JEPA or Future-Recon on the frozen stage-0 encoder")
    common(p1)
    p1.add_argument("--stage0", required=True, help="stage-0 checkpoint (RUN/stage0.pt)")
    p1.add_argument("--method", required=True, choices=METHODS, help="stage-1 objective")
    p1.add_argument("--seed", type=int, required=True, help="outer training seed")

    pp = sub.add_parser("planner", help="a receiver-local planner (plan encoder + plan head) from a stage-1 run")
    pp.add_argument("--preset", choices=("paper", "paper-v1", "smoke"), default="paper",
                    help="planner preset; its branches are swarm-data branches --preset planner / planner-v1 / "
                         "planner-smoke (the world the stage-1 run was trained in)")
    pp.add_argument("--stage1", required=True, help="stage-1 run folder (RUN/deploy.pt, RUN/config.json)")
    pp.add_argument("--method", required=True, choices=METHODS, help="the run's stage-1 objective (checked)")
    pp.add_argument("--seed", type=int, required=True, help="planner training seed")
    pp.add_argument("--out", required=True, help="planner folder (OUT/planner.pt + manifest.json; resumed)")
    pp.add_argument("--branches", default=None, help="planner branch dataset (default: generated in OUT/branches)")
    pp.add_argument("--stage0", default=None,
                    help="the run's stage-0 checkpoint (default: the one RUN/config.json names, else the cohort's "
                         "stage0/stage0.pt; its sha256 must match the run's)")
    add_set_option(pp, what="a field of the planner config", example="head_epochs=10")
    pp.add_argument("--threads", type=int, default=1, metavar="T", help="torch threads (default 1)")
    add_verbosity_flags(pp)

    describe = sub.add_parser("describe", help="print parameter counts of both methods, or what a checkpoint is")
    describe.add_argument("checkpoint", nargs="?", metavar="CKPT",
                          help="a stage-0, stage-1 or deploy checkpoint: print its kind and, for stage 0, its "
                               "schedule, stopping reason and criteria figures")
    add_verbosity_flags(describe)
    return parser


def _resolve_config(args: argparse.Namespace, stage: str):
    cfg = preset(args.preset, stage)
    flags: dict[str, object] = {}
    if getattr(args, "seed", None) is not None:
        flags["seed"] = args.seed
    if stage == "stage1":
        flags["method"] = args.method
    cfg = cfg.replace(**flags)
    # --set wins over flags only for keys the flags do not pin; a clash is a user error.
    pinned = [a.key for a in args.overrides if a.key in flags]
    if pinned:
        raise ConfigError(f"--set {pinned[0]}=... conflicts with the --{pinned[0]} flag")
    return cfg.with_overrides([f"{a.key}={a.value}" for a in args.overrides])


def _preset_hint(args: argparse.Namespace, stage: str) -> str:
    """`` (it was made with --preset P: ...)`` when the run folder's recorded config is another
    preset's (with this command's seed, method and --set), else ``""``: a rerun or resume with
    the wrong --preset is the usual cause of "trained with a different config"."""
    from training.config import config_to_dict

    name = "stage0_config.json" if stage == "stage0" else "config.json"
    try:
        recorded = json.loads((Path(args.out) / name).read_text())["config"]
    except (OSError, ValueError, KeyError, TypeError):
        return ""
    for other in PRESETS:
        if other == args.preset:
            continue
        try:
            expected = config_to_dict(_resolve_config(argparse.Namespace(**{**vars(args), "preset": other}), stage))
        except ValueError:
            continue
        if all(recorded.get(k) == v for k, v in expected.items() if k in recorded):
            return f" (it was made with --preset {other}: rerun with --preset {other})"
    return ""


# More intra-op threads than this only oversubscribes the cores; far more crashes or hangs torch.
MAX_THREADS_PER_CPU, MAX_THREADS = 4, 256


def thread_limit() -> int:
    """Largest accepted ``--threads``: 4 per CPU core, at most 256."""
    return max(1, min(MAX_THREADS, MAX_THREADS_PER_CPU * (os.cpu_count() or 1)))


def _open_dataset(path: str):
    """Open and fully verify a dataset: manifest consistent with its config, every file's sha256.

    Checkpoints record the manifest sha256 as the dataset's identity, so an edited data file or
    manifest must be refused before training (hashing the paper dataset, ~70 MB, takes < 1 s)."""
    from training.data import DatasetError, open_dataset

    try:
        dataset = open_dataset(path)
        dataset.check_manifest()
        dataset.verify()
    except DatasetError as exc:
        raise UsageError(f"swarm-train: error: {exc}") from None
    return dataset


def run(argv: Sequence[str] | None) -> int:
    """Parse ``argv`` and run the subcommand (raises UsageError / ConfigError on user error)."""
    args = build_parser().parse_args(argv)
    with configure_logging("swarm-train", args, ("training",)):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    if args.command == "describe":
        if args.checkpoint is not None:
            from training.checkpointing import CheckpointError
            from training.describe_checkpoint import describe_checkpoint

            try:
                print(describe_checkpoint(args.checkpoint))
            except CheckpointError as exc:
                raise UsageError(f"swarm-train: error: {exc}") from None
            return 0
        from training.describe import describe_text

        print(describe_text())
        return 0
    if args.command == "planner":
        from training.planner.cli import run_planner

        return run_planner(args)
    from training.checkpointing import CheckpointError, TrainingDiverged
    from training.data import DatasetError

    if not 0 <= args.threads <= thread_limit():
        raise UsageError(f"swarm-train: error: --threads must be 1..{thread_limit()} (4 per CPU core, at most "
                         f"{MAX_THREADS}; 0 = torch's default), got {args.threads}")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    progress = not args.no_progress and verbosity(args) <= logging.INFO
    try:
        cfg = _resolve_config(args, args.command)
        log.debug("resolved %s config (--preset %s + flags + --set): %s", args.command, args.preset,
                  json.dumps(cfg.to_dict()))
        log.debug("dataset %s, run folder %s%s", Path(args.data).absolute(), Path(args.out).absolute(),
                  f", stage-0 checkpoint {Path(args.stage0).absolute()}" if args.command == "stage1" else "")
        if args.command == "stage0":
            from training.stage0 import train_stage0

            result = train_stage0(cfg, _open_dataset(args.data), args.out, progress=progress)
        else:
            from training.stage1 import train_stage1

            result = train_stage1(cfg, _open_dataset(args.data), args.stage0, args.out, progress=progress)
    except (ConfigError, DatasetError) as exc:  # DatasetError: e.g. a split the run needs
        raise UsageError(f"swarm-train: error: {exc}") from None
    except CheckpointError as exc:
        hint = _preset_hint(args, args.command) if "different config" in str(exc) else ""
        raise UsageError(f"swarm-train: error: {exc}{hint}") from None
    except TrainingDiverged as exc:  # not bad input: the run failed (exit 1), its last good epoch is kept
        raise UsageError(f"swarm-train: error: {exc}", code=1) from None
    print(result.summary)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: ``swarm-train`` (returns the exit code)."""
    return run_cli("swarm-train", run, argv, user_errors=(ConfigError,))


if __name__ == "__main__":
    sys.exit(main())
