"""`swarm-data`: generate a dataset family (the paper's Table II, or a smoke-sized one).

    swarm-data --preset paper --out data/paper
    swarm-data --preset smoke --out /tmp/smoke --seed 3 --force
    swarm-data --preset paper --dry-run                       # print the plan, simulate nothing
    swarm-data --preset paper --out d --set tasks=flocking,coverage --set split.train.episodes=60 \\
        --set split.size_ood.sizes=36,72 --set steps=120 --set pointmass.kick_episode_prob=0

Every DataConfig field is a ``--set`` key (``DATA_KEYS``): ``seed``, ``tasks``, ``steps``,
``process_noise``, ``splits`` (the splits to generate), ``split.NAME.episodes|sizes|graph`` and
``pointmass.FIELD`` (a PointMassConfig field, VALUE parsed as JSON). The explicit flags (--seed,
--steps, --train-episodes, --pointmass K=V, ...) are aliases of those keys; all apply in
command-line order. Bad flags, keys or values: one line on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from swarm_common.cli import (Assignment, OneLineParser, UsageError, add_alias, add_set_option,
                              add_verbosity_flags, configure_logging, float_value, int_value, verbosity)
from swarm_common.termination import terminate_as_interrupt
from training.data.config import SPLIT_NAMES, ConfigError, DataConfig, PRESETS, preset
from training.data.manifest import plan_splits
from training.data.writer import DestinationError, check_plan, write_dataset

PROG = "swarm-data"
log = logging.getLogger("training.cli_data")  # not __name__: that is "__main__" under python -m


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


def _json_or_text(raw: str) -> Any:
    try:
        return json.loads(raw)  # numbers, true/false, [lists]; anything else is a plain string
    except ValueError:
        return raw


def _key_value(text: str) -> tuple[str, Any]:
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key.strip(), _json_or_text(raw)


# ``--set`` keys and the parser of their text; NAME is a split, FIELD a PointMassConfig field.
TOP_KEYS: dict[str, Callable[[str], Any]] = {"seed": int_value, "world": str, "tasks": _name_list, "steps": int_value,
                                             "process_noise": float_value, "splits": _name_list}
SPLIT_KEYS: dict[str, Callable[[str], Any]] = {"episodes": int_value, "sizes": _int_list, "graph": str}
DATA_KEYS = (*TOP_KEYS, *(f"split.NAME.{k}" for k in SPLIT_KEYS), "pointmass.FIELD")


def _flag(split: str) -> str:
    return split.replace("_", "-")


def build_parser() -> argparse.ArgumentParser:
    """The swarm-data argument parser: ``--set`` for every DataConfig field, the explicit flags as
    its aliases (both collect ``Assignment`` s in ``args.overrides``)."""
    p = OneLineParser(prog=PROG, description="Generate a CS-JEPA swarm dataset family (atomic write). "
                      "`swarm-data branches --help`: the counterfactual-branch dataset.")
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper", help="base config")
    p.add_argument("--out", metavar="DIR", help="output folder (refused if it exists, unless --force; "
                   "required unless --dry-run; default: none)")
    p.add_argument("--force", action="store_true", help="replace an existing dataset once the new one is complete "
                   "(refused if the folder holds anything but the dataset)")
    p.add_argument("--dry-run", action="store_true", help="print the episode plan and exit without simulating")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_verbosity_flags(p)
    add_set_option(p, what=f"a data config field: {', '.join(DATA_KEYS)}", example="split.train.graph=ring")
    add_alias(p, "--seed", key="seed", type=int, metavar="S", help="base seed of every episode seed")
    add_alias(p, "--world", key="world", metavar="NAME", help="world the episodes are drawn in (physics_server.worlds)")
    add_alias(p, "--tasks", key="tasks", type=_name_list, metavar="A,B", help="comma-separated task names")
    add_alias(p, "--steps", key="steps", type=int, metavar="T", help="frames per episode (>= 20)")
    add_alias(p, "--process-noise", "--noise", key="process_noise", type=float, metavar="X", help="process noise std")
    add_alias(p, "--splits", key="splits", type=_name_list, metavar="A,B",
              default_text="every split of the preset", help="generate only these splits (comma-separated)")
    add_alias(p, "--pointmass", key=lambda kv: (f"pointmass.{kv[0]}", kv[1]), type=_key_value, metavar="KEY=VALUE",
              shown="pointmass.KEY=VALUE", help="override a PointMassConfig field (repeatable; VALUE parsed as JSON)")
    for split in SPLIT_NAMES:
        f = _flag(split)
        add_alias(p, f"--{f}-episodes", key=f"split.{split}.episodes", type=int, metavar="E",
                  help=f"episodes in {split}")
        add_alias(p, f"--{f}-sizes", key=f"split.{split}.sizes", type=_int_list, metavar="N,N",
                  help=f"swarm sizes of {split}")
        add_alias(p, f"--{f}-graph", key=f"split.{split}.graph", metavar="GRAPH", help=f"graph of {split}")
    return p


def _unknown_key(item: Assignment) -> ConfigError:
    return ConfigError(f"--set: unknown data config key {item.key!r} (known: {', '.join(DATA_KEYS)})")


def config_from_args(args: argparse.Namespace) -> DataConfig:
    """Apply the assignments (``--set`` and its aliases, in order) to the chosen preset;
    ConfigError (one line) on an unknown key or a bad combination."""
    cfg = preset(args.preset)
    top: dict[str, Any] = {}
    split_changes: dict[str, dict[str, Any]] = {}
    pointmass = dict(cfg.pointmass)
    selected: Assignment | None = None
    for item in args.overrides:
        head, _, rest = item.key.partition(".")
        if item.key in TOP_KEYS:
            value = item.parsed(TOP_KEYS[item.key], ConfigError)
            if item.key == "splits":
                selected = item._replace(value=value)
            else:
                top[item.key] = value
        elif head == "split":
            name, _, field = rest.partition(".")
            if name not in SPLIT_NAMES:
                raise ConfigError(f"--set {item.key}: unknown split {name!r} (known: {', '.join(SPLIT_NAMES)})")
            if field not in SPLIT_KEYS:
                raise _unknown_key(item)
            split_changes.setdefault(name, {})[field] = item.parsed(SPLIT_KEYS[field], ConfigError)
        elif head == "pointmass" and rest:
            pointmass[rest] = item.parsed(_json_or_text, ConfigError)
        else:
            raise _unknown_key(item)
    splits = [dataclasses.replace(spec, **split_changes.get(spec.name, {})) for spec in cfg.splits]
    if selected is not None:
        unknown = [s for s in selected.value if s not in {sp.name for sp in splits}]
        if unknown:
            flag = selected.flag if selected.flag != "--set" else "--set splits"
            raise ConfigError(f"{flag}: unknown split(s) {', '.join(unknown)} (known: {', '.join(SPLIT_NAMES)})")
        splits = [sp for sp in splits if sp.name in selected.value]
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
    """Entry point of `swarm-data`; returns the process exit code (2 for user errors).
    ``swarm-data branches ...`` is training.cli_branches (a counterfactual-branch dataset)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["branches"]:
        from training.cli_branches import main as branches_main

        return branches_main(argv[1:])
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:  # one line: a bad flag or value
        print(exc, file=sys.stderr)
        return exc.code
    except SystemExit as exc:  # --help printed
        return int(exc.code or 0)
    with configure_logging(PROG, args, ("training",)):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    try:
        cfg = config_from_args(args)
        log.debug("resolved data config (--preset %s + overrides): %s", args.preset, json.dumps(cfg.to_dict()))
        if args.dry_run:
            check_plan(cfg)  # a dry run refuses what a real run would
            _print_plan(cfg)
            return 0
        if not args.out:
            raise ConfigError("--out DIR is required (or use --dry-run)")
        log.debug("output folder: %s", Path(args.out).absolute())
        start = time.perf_counter()
        progress = not args.no_progress and verbosity(args) <= logging.INFO
        with terminate_as_interrupt():  # SIGTERM runs the writer's cleanup too
            manifest = write_dataset(cfg, args.out, force=args.force, progress=progress)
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
