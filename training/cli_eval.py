"""``swarm-eval``: label-efficiency evaluation of paired stage-1 runs.

    swarm-eval --data DIR --runs RUN [RUN ...] --out OUT [--preset paper|smoke] [--stride S]
               [--set KEY=VALUE ...] [--no-cache] [--no-oracle] [--no-progress] [-v | -q]
    swarm-eval oracle --data DIR [--stage0 STAGE0.pt] --out OUT [--preset paper|smoke]
               [--set KEY=VALUE ...] [--families SPLIT ...] [--rows ROW ...] [-v | -q]

Method and seed come from each ``RUN/config.json``; runs are paired by seed.  Writes
``OUT/results.json`` (everything), ``OUT/table.md`` (paper Table III layout) and three PNG figures;
per-run probe scores are cached in ``OUT/cache/<run>.npz`` keyed by the run's ``deploy.pt`` sha256,
the dataset manifest sha256 and the score-relevant eval config (a damaged cache file is noted and
recomputed); the oracle rows beside them (``training.eval.eval_oracle``) in ``OUT/oracle/``, reused
while the dataset and config are the same (``--no-oracle``: none).  When done it prints the headline (per probe, the equal-weighted accuracy and agreement
AUC deltas with intervals and p) on stdout.  Refusals (unknown or corrupt run, a run whose ``config.json`` and ``deploy.pt`` disagree
on method or seed, dataset mismatch or a dataset file that fails its manifest sha256, pair without a
shared stage-0 encoder, bad config value, ``--out`` not a folder) are one line and exit code 2.

``swarm-eval oracle`` needs no run: it scores the same probes on the dataset's true targets
(``training.eval.oracle``; docs/oracle.md).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import typing
from pathlib import Path
from typing import Sequence

from training.eval.evaluate_runs import EvalRequest, evaluate_runs, progress_lines
from training.eval.headline import headline_lines
from training.eval.pipeline import EvalConfig, EvalConfigError, preset
from swarm_common.cli import (OneLineParser, add_alias, add_set_option, add_verbosity_flags, configure_logging,
                              run_cli, verbosity)

log = logging.getLogger("training.cli_eval")  # not __name__: that is "__main__" under python -m


def build_parser() -> argparse.ArgumentParser:
    """The ``swarm-eval`` argument parser."""
    p = OneLineParser(prog="swarm-eval", description="label-efficiency evaluation of paired stage-1 runs",
                      epilog="swarm-eval oracle --help: probes on a dataset's true targets, no run needed")
    p.add_argument("--data", required=True, help="dataset folder (swarm-data --out)")
    p.add_argument("--runs", required=True, nargs="+", help="stage-1 run folders of both methods")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--preset", choices=("paper", "paper-v1", "smoke"), default="paper",
                   help="eval preset (paper-v1 is paper's protocol; smoke for a swarm-data --preset smoke dataset)")
    add_set_option(p, what="an eval config field (lists comma-separated; an unknown key lists them all)",
                   example="budgets=2,4,8")
    add_alias(p, "--stride", key="window_stride", type=int, metavar="S", help="evaluate every S-th window")
    p.add_argument("--no-cache", action="store_true", help="recompute every run even if cached")
    p.add_argument("--no-oracle", action="store_true",
                   help="no oracle rows (persistence, probes on the true targets) beside the methods")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    add_verbosity_flags(p)
    p.add_argument("--score-only", action="store_true",
                   help="score and cache the given runs (no pairing, no report): lets a cohort's runs be "
                        "scored as they finish; a later full call reads the cache")
    return p


def resolve_config(args: argparse.Namespace) -> EvalConfig:
    """Preset, then ``--set`` and ``--stride`` (its alias) in order (typed by the field's default)."""
    data = preset(args.preset).to_dict()
    overridden = set()
    for item in args.overrides:
        key, raw = item.key, item.value
        if key not in data:
            raise EvalConfigError(f"--set expects KEY=VALUE with a known key, got {f'{key}={raw}'!r} "
                                  f"(known: {', '.join(sorted(data))})")
        overridden.add(key)
        if not item.raw:  # an alias's value, parsed by its flag
            data[key] = raw
            continue
        default = data[key]
        try:
            if isinstance(default, list):
                kind = _item_type(key)
                data[key] = [kind(part) for part in raw.split(",") if part.strip()]
            else:
                data[key] = type(default)(raw)
        except ValueError:
            raise EvalConfigError(f"--set {key}: cannot parse {raw!r}") from None
    if "budgets" in overridden and "auc_weights" not in overridden:
        # The preset's weights were derived from its own budgets: derive them again for the new ones.
        data["auc_weights"] = None
    return EvalConfig.from_dict(data)


def _item_type(key: str) -> type:
    """The element type of the tuple-valued ``EvalConfig`` field ``key`` (from its annotation, so an
    empty default, e.g. ``ridge_alpha_grid = ()``, still parses as numbers)."""
    hint = typing.get_type_hints(EvalConfig)[key]  # e.g. tuple[float, ...] or tuple[float, ...] | None
    for option in (typing.get_args(hint) if typing.get_origin(hint) is not tuple else (hint,)):
        if typing.get_origin(option) is tuple:
            return typing.get_args(option)[0]
    raise EvalConfigError(f"--set {key}: not a list field")


def build_oracle_parser() -> argparse.ArgumentParser:
    """The ``swarm-eval oracle`` argument parser (``training.eval.oracle``)."""
    from training.eval.oracle_config import ROWS

    p = OneLineParser(prog="swarm-eval oracle",
                      description="what a dataset allows a probe: probes on the true targets, the constant, "
                                  "persistence and label statistics, with pass/fail criteria")
    p.add_argument("--data", required=True, help="dataset folder (swarm-data --out)")
    p.add_argument("--stage0", help="stage-0 checkpoint: its target encoder gives the true Z(t+4) rows")
    p.add_argument("--out", required=True, help="output folder (oracle.json, oracle.md, oracle.png)")
    p.add_argument("--preset", choices=("paper", "smoke"), default="paper",
                   help="oracle preset (smoke for a swarm-data --preset smoke dataset)")
    add_set_option(p, what="an oracle or eval config field (lists comma-separated)", example="c1_ratio=3")
    p.add_argument("--families", nargs="+", metavar="SPLIT", help="scored splits (default: model_selection "
                   "and the four test families)")
    p.add_argument("--rows", nargs="+", choices=ROWS, metavar="ROW",
                   help=f"rows to compute (default: all; the constant always): {', '.join(ROWS)}")
    add_verbosity_flags(p)
    return p


def run_oracle_command(argv: Sequence[str]) -> int:
    """``swarm-eval oracle ARGS``: compute and write the oracle report, print its criteria."""
    from training.eval.oracle import run_oracle
    from training.eval.oracle_config import resolve_oracle_config

    args = build_oracle_parser().parse_args(argv)
    with configure_logging("swarm-eval", args, ("training",)):
        overrides = [(item.key, str(item.value)) for item in args.overrides]
        if args.families:
            overrides.append(("families", ",".join(args.families)))
        cfg = resolve_oracle_config(args.preset, overrides)
        log.debug("resolved oracle config: %s", json.dumps(cfg.to_dict()))
        report = run_oracle(args.data, args.out, cfg, stage0=args.stage0, rows=args.rows,
                            progress=verbosity(args) <= logging.INFO)
        for group, judged in report["criteria"].items():  # the result, on stdout like the headline
            verdicts = ", ".join(f"{name} {'-' if v is None else ('pass' if v['pass'] else 'fail')}"
                                 for name, v in judged.items())
            print(f"{group}: {verdicts}")
        log.info("wrote %s", Path(args.out) / "oracle.json")
    return 0


def run(argv: Sequence[str] | None) -> int:
    """Parse ``argv`` and evaluate (raises ``UsageError`` / ``EvalConfigError`` on user error);
    ``oracle ...`` runs ``swarm-eval oracle``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["oracle"]:
        return run_oracle_command(argv[1:])
    args = build_parser().parse_args(argv)
    with configure_logging("swarm-eval", args, ("training",)):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    cfg = resolve_config(args)
    log.debug("resolved eval config (--preset %s + --set): %s", args.preset, json.dumps(cfg.to_dict()))
    log.debug("dataset %s, output folder %s, runs %s", Path(args.data).absolute(), Path(args.out).absolute(),
              ", ".join(str(Path(r).absolute()) for r in args.runs))
    request = EvalRequest(data=args.data, runs=args.runs, out=Path(args.out), cfg=cfg, use_cache=not args.no_cache,
                          score_only=args.score_only,
                          progress=not args.no_progress and verbosity(args) <= logging.INFO, preset=args.preset,
                          oracle=not args.no_oracle)
    outcome = evaluate_runs(request)
    say = progress_lines(request.progress)
    if args.score_only:
        say(f"scored {outcome.runs_scored} run(s) into {request.out / 'cache'}; no report (--score-only)")
    else:
        say(f"wrote {outcome.written[0]} and {', '.join(p.name for p in outcome.written[1:])}")
        print("\n".join(headline_lines(outcome.results or {})))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: ``swarm-eval`` (returns the exit code)."""
    return run_cli("swarm-eval", run, argv, user_errors=(EvalConfigError,),
                   interrupted="rerun the same command; finished runs are cached")


if __name__ == "__main__":
    sys.exit(main())
