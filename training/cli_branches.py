"""``swarm-data branches``: generate a counterfactual-branch dataset (docs/branches.md).

    swarm-data branches --preset paper|paper-v1|smoke|planner|planner-v1|planner-smoke --out DIR
                        [--seed S] [--world W] [--set KEY=VALUE ...] [--force] [-q]

``--set`` keys (``BRANCH_KEYS``): ``seed``, ``world``, ``tasks``, ``graph``, ``context``, ``steps``,
``family.levels|n_segments|segment_steps`` (a sequence family's: paper presets),
``family.cohesion_levels|cruise_levels|hold_steps`` (a grid's: planner presets) and
``train|test.sizes|episodes|contexts``; --seed and --world are aliases. Bad flags, keys or values: one line on stderr, exit code 2, nothing written.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from typing import Any, Callable, Sequence

from swarm_common.cli import (OneLineParser, UsageError, add_alias, add_set_option, add_verbosity_flags,
                              configure_logging, float_value, int_value, verbosity)
from swarm_common.termination import terminate_as_interrupt
from physics_server.branches import PlanFamily
from training.data.branch_config import BRANCH_PRESETS, BRANCH_SPLITS, BranchDataConfig, branch_preset
from training.data.config import ConfigError
from training.data.destination import DestinationError

PROG = "swarm-data branches"
log = logging.getLogger("training.cli_branches")


def _names(text: str) -> tuple[str, ...]:
    values = tuple(v.strip() for v in text.split(",") if v.strip())
    if not values:
        raise argparse.ArgumentTypeError("expected at least one name")
    return values


def _list_of(parse: Callable[[str], Any]) -> Callable[[str], tuple]:
    def parse_list(text: str) -> tuple:
        values = tuple(parse(v.strip()) for v in text.strip("[]").split(",") if v.strip())
        if not values:
            raise argparse.ArgumentTypeError("expected at least one value")
        return values
    return parse_list


TOP_KEYS: dict[str, Callable[[str], Any]] = {"seed": int_value, "world": str, "tasks": _names, "graph": str,
                                             "context": int_value, "steps": int_value}
FAMILY_KEYS: dict[str, Callable[[str], Any]] = {"levels": _list_of(float_value), "n_segments": int_value,
                                                "segment_steps": int_value}
GRID_KEYS: dict[str, Callable[[str], Any]] = {"cohesion_levels": _list_of(float_value),
                                              "cruise_levels": _list_of(float_value), "hold_steps": int_value}
SPLIT_KEYS: dict[str, Callable[[str], Any]] = {"sizes": _list_of(int_value), "episodes": int_value,
                                               "contexts": int_value}
BRANCH_KEYS = (*TOP_KEYS, *(f"family.{k}" for k in (*FAMILY_KEYS, *GRID_KEYS)),
               *(f"{s}.{k}" for s in BRANCH_SPLITS for k in SPLIT_KEYS))


def build_parser() -> argparse.ArgumentParser:
    """The ``swarm-data branches`` parser; ``--set`` and its aliases collect in ``args.overrides``."""
    p = OneLineParser(prog=PROG, description="Generate a counterfactual-branch dataset (atomic write).")
    p.add_argument("--preset", choices=sorted(BRANCH_PRESETS), default="paper", help="base config")
    p.add_argument("--out", metavar="DIR", required=True, help="output folder (refused if it exists, unless --force)")
    p.add_argument("--force", action="store_true", help="replace an existing branch dataset once the new one is complete")
    add_verbosity_flags(p)
    add_set_option(p, what=f"a branch config field: {', '.join(BRANCH_KEYS)}", example="test.sizes=8,16")
    add_alias(p, "--seed", key="seed", type=int, metavar="S", help="base seed of every episode seed")
    add_alias(p, "--world", key="world", metavar="NAME", help="world the episodes are drawn in (physics_server.worlds)")
    return p


def config_from_args(args: argparse.Namespace) -> BranchDataConfig:
    """The preset with the assignments applied in order; ConfigError (one line) on a bad one."""
    cfg = branch_preset(args.preset)
    family_keys, kind = (FAMILY_KEYS, "sequence") if isinstance(cfg.family, PlanFamily) else (GRID_KEYS, "grid")
    top: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for item in args.overrides:
        head, _, field = item.key.partition(".")
        if item.key in TOP_KEYS:
            top[item.key] = item.parsed(TOP_KEYS[item.key], ConfigError)
        elif head == "family" and field in family_keys:
            nested.setdefault(head, {})[field] = item.parsed(family_keys[field], ConfigError)
        elif head == "family" and field in {**FAMILY_KEYS, **GRID_KEYS}:
            raise ConfigError(f"--set: preset {args.preset} has a {kind} plan family, which has no {field!r} "
                              f"(its keys: {', '.join(f'family.{k}' for k in family_keys)})")
        elif head in BRANCH_SPLITS and field in SPLIT_KEYS:
            nested.setdefault(head, {})[field] = item.parsed(SPLIT_KEYS[field], ConfigError)
        else:
            raise ConfigError(f"--set: unknown branch config key {item.key!r} (known: {', '.join(BRANCH_KEYS)})")
    try:
        changed = {name: dataclasses.replace(getattr(cfg, name), **fields) for name, fields in nested.items()}
    except ValueError as exc:  # the plan family's own checks
        raise ConfigError(f"--set family: {exc}") from None
    return dataclasses.replace(cfg, **top, **changed).validate()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``swarm-data branches`` (argv without the word ``branches``); the exit code."""
    try:
        args = build_parser().parse_args(argv)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return exc.code
    except SystemExit as exc:  # --help printed
        return int(exc.code or 0)
    with configure_logging(PROG, args, ("training",)):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from training.data.branch_writer import write_branch_dataset

    try:
        cfg = config_from_args(args)
        start = time.perf_counter()
        with terminate_as_interrupt():  # SIGTERM runs the writer's cleanup too
            manifest = write_branch_dataset(cfg, args.out, force=args.force,
                                            progress=verbosity(args) <= logging.INFO)
        elapsed = time.perf_counter() - start
    except (ConfigError, DestinationError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{PROG}: error: writing {args.out} failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; {args.out} was not created or changed", file=sys.stderr)
        return 130
    episodes = [e for s in manifest["splits"] for e in s["episodes"]]
    n_branches = sum(len(e["context_frames"]) for e in episodes) * cfg.family.n_plans
    print(f"wrote {len(episodes)} episodes with {n_branches} branches to {args.out} in {elapsed:.1f} s")
    return 0
