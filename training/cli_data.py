"""`swarm-data`: generate a dataset family (the paper's Table II, or a smoke-sized one).

    swarm-data --preset paper --out data/paper
    swarm-data --preset smoke --out /tmp/smoke --seed 3 --force
    swarm-data --preset paper --dry-run                       # print the plan, simulate nothing
    swarm-data --preset paper --out d --tasks flocking,coverage --train-episodes 60 \\
        --size-ood-sizes 36,72 --steps 120 --process-noise 0.05 --pointmass KEY=VALUE

Every DataConfig field has a flag; per-split fields are --<split>-episodes / -sizes / -graph
(split names with '-' for '_'). Bad flags or values: one line on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from typing import Any, Sequence

from swarm_common.termination import terminate_as_interrupt
from training.data.config import SPLIT_NAMES, ConfigError, DataConfig, PRESETS, preset
from training.data.manifest import plan_splits
from training.data.writer import DestinationError, check_plan, write_dataset

PROG = "swarm-data"


class _OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line (no usage dump) and exits 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _int_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one integer")
    return values


def _name_list(text: str) -> tuple[str, ...]:
    values = tuple(v.strip() for v in text.split(",") if v.strip())
    if not values:
        raise argparse.ArgumentTypeError("expected at least one name")
    return values


def _key_value(text: str) -> tuple[str, Any]:
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        value = json.loads(raw)  # numbers, true/false, [lists]; anything else is a plain string
    except ValueError:
        value = raw
    return key.strip(), value


def _flag(split: str) -> str:
    return split.replace("_", "-")


def build_parser() -> argparse.ArgumentParser:
    """The swarm-data argument parser (every DataConfig field is a flag; None = keep preset)."""
    p = _OneLineParser(prog=PROG, description="Generate a CS-JEPA swarm dataset family (atomic write).")
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper", help="base config (default: paper)")
    p.add_argument("--out", metavar="DIR", help="output folder (refused if it exists, unless --force)")
    p.add_argument("--force", action="store_true", help="replace an existing dataset once the new one is complete "
                   "(refused if the folder holds anything but the dataset)")
    p.add_argument("--dry-run", action="store_true", help="print the episode plan and exit without simulating")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--seed", type=int, metavar="S", help="base seed of every episode seed")
    p.add_argument("--tasks", type=_name_list, metavar="A,B", help="comma-separated task names")
    p.add_argument("--steps", type=int, metavar="T", help="frames per episode (>= 20)")
    p.add_argument("--process-noise", "--noise", dest="process_noise", type=float, metavar="X",
                   help="process noise std")
    p.add_argument("--splits", type=_name_list, metavar="A,B", help="generate only these splits (comma-separated)")
    p.add_argument("--pointmass", type=_key_value, action="append", default=[], metavar="KEY=VALUE",
                   help="override a PointMassConfig field (repeatable; VALUE parsed as JSON)")
    for split in SPLIT_NAMES:
        f = _flag(split)
        p.add_argument(f"--{f}-episodes", dest=f"{split}__episodes", type=int, metavar="E",
                       help=f"episodes in {split}")
        p.add_argument(f"--{f}-sizes", dest=f"{split}__sizes", type=_int_list, metavar="N,N",
                       help=f"swarm sizes of {split}")
        p.add_argument(f"--{f}-graph", dest=f"{split}__graph", metavar="GRAPH", help=f"graph of {split}")
    return p


def config_from_args(args: argparse.Namespace) -> DataConfig:
    """Apply the flags to the chosen preset; ConfigError (one line) on a bad combination."""
    cfg = preset(args.preset)
    top: dict[str, Any] = {k: getattr(args, k) for k in ("seed", "tasks", "steps", "process_noise")
                           if getattr(args, k) is not None}
    splits = list(cfg.splits)
    for i, spec in enumerate(splits):
        changes = {fld: getattr(args, f"{spec.name}__{fld}") for fld in ("episodes", "sizes", "graph")}
        changes = {k: v for k, v in changes.items() if v is not None}
        if changes:
            splits[i] = dataclasses.replace(spec, **changes)
    if args.splits is not None:
        unknown = [s for s in args.splits if s not in {sp.name for sp in splits}]
        if unknown:
            raise ConfigError(f"--splits: unknown split(s) {', '.join(unknown)} (known: {', '.join(SPLIT_NAMES)})")
        splits = [sp for sp in splits if sp.name in args.splits]
    pointmass = dict(cfg.pointmass)
    for key, value in args.pointmass:
        pointmass[key] = value
    return dataclasses.replace(cfg, **top, splits=tuple(splits), pointmass=pointmass).validate()


def _print_plan(cfg: DataConfig) -> None:
    total = 0
    for name, groups in plan_splits(cfg).items():
        n = sum(len(g.episodes) for g in groups)
        total += n
        strata = ", ".join(f"{g.task}/N{g.n_robots}: {len(g.episodes)}" for g in groups)
        print(f"{name:16s} {groups[0].graph:11s} {n:4d} episodes  ({strata})")
    print(f"total {total} episodes of {cfg.steps} frames, seed {cfg.seed}")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `swarm-data`; returns the process exit code (2 for user errors)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed its one line (or the help)
        return int(exc.code or 0)
    try:
        cfg = config_from_args(args)
        if args.dry_run:
            check_plan(cfg)  # a dry run refuses what a real run would
            _print_plan(cfg)
            return 0
        if not args.out:
            raise ConfigError("--out DIR is required (or use --dry-run)")
        start = time.perf_counter()
        with terminate_as_interrupt():  # SIGTERM runs the writer's cleanup too
            manifest = write_dataset(cfg, args.out, force=args.force, progress=not args.no_progress)
        elapsed = time.perf_counter() - start
    except (ConfigError, DestinationError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # an I/O failure while writing (disk full, ...): nothing was published
        print(f"{PROG}: error: writing {args.out} failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; {args.out} was not created or changed", file=sys.stderr)
        return 130
    n_episodes = sum(len(s["episodes"]) for s in manifest["splits"])
    print(f"wrote {n_episodes} episodes in {len(manifest['splits'])} splits to {args.out} "
          f"({len(manifest['files'])} files) in {elapsed:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
