"""``swarm-eval``: label-efficiency evaluation of paired stage-1 runs.

    swarm-eval --data DIR --runs RUN [RUN ...] --out OUT [--preset paper|smoke] [--stride S]
               [--set KEY=VALUE ...] [--no-cache] [--no-progress]

Method and seed come from each ``RUN/config.json``; runs are paired by seed.  Writes
``OUT/results.json`` (everything), ``OUT/table.md`` (paper Table III layout) and three PNG figures;
per-run probe scores are cached in ``OUT/cache/<run>.npz`` keyed by the run's ``deploy.pt`` sha256,
the dataset manifest sha256 and the score-relevant eval config (a damaged cache file is noted and
recomputed).  Refusals (unknown or corrupt run, a run whose ``config.json`` and ``deploy.pt`` disagree
on method or seed, dataset mismatch or a dataset file that fails its manifest sha256, pair without a
shared stage-0 encoder, bad config value, ``--out`` not a folder) are one line and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
import typing
from pathlib import Path
from typing import Sequence

from training.eval.evaluate_runs import EvalRequest, evaluate_runs, progress_lines
from training.eval.pipeline import EvalConfig, EvalConfigError, preset
from swarm_common.cli import OneLineParser, run_cli


def build_parser() -> argparse.ArgumentParser:
    """The ``swarm-eval`` argument parser."""
    p = OneLineParser(prog="swarm-eval", description="label-efficiency evaluation of paired stage-1 runs")
    p.add_argument("--data", required=True, help="dataset folder (swarm-data --out)")
    p.add_argument("--runs", required=True, nargs="+", help="stage-1 run folders of both methods")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--preset", choices=("paper", "smoke"), default="paper", help="eval preset (default paper)")
    p.add_argument("--stride", type=int, help="evaluate every S-th window (default: preset's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override an eval config field (repeatable; lists comma-separated)")
    p.add_argument("--no-cache", action="store_true", help="recompute every run even if cached")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    p.add_argument("--score-only", action="store_true",
                   help="score and cache the given runs (no pairing, no report): lets a cohort's runs be "
                        "scored as they finish; a later full call reads the cache")
    return p


def resolve_config(args: argparse.Namespace) -> EvalConfig:
    """Preset, then ``--stride``, then ``--set`` overrides (typed by the field's default)."""
    data = preset(args.preset).to_dict()
    if args.stride is not None:
        data["window_stride"] = args.stride
    overridden = set()
    for item in args.overrides:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or key not in data:
            raise EvalConfigError(f"--set expects KEY=VALUE with a known key, got {item!r} "
                                  f"(known: {', '.join(sorted(data))})")
        default = data[key]
        try:
            if isinstance(default, list):
                kind = _item_type(key)
                data[key] = [kind(part) for part in raw.split(",") if part.strip()]
            else:
                data[key] = type(default)(raw)
        except ValueError:
            raise EvalConfigError(f"--set {key}: cannot parse {raw!r}") from None
        overridden.add(key)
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


def run(argv: Sequence[str] | None) -> int:
    """Parse ``argv`` and evaluate (raises ``UsageError`` / ``EvalConfigError`` on user error)."""
    args = build_parser().parse_args(argv)
    request = EvalRequest(data=args.data, runs=args.runs, out=Path(args.out), cfg=resolve_config(args),
                          use_cache=not args.no_cache, score_only=args.score_only, progress=not args.no_progress,
                          preset=args.preset)
    outcome = evaluate_runs(request)
    say = progress_lines(request.progress)
    if args.score_only:
        say(f"scored {outcome.runs_scored} run(s) into {request.out / 'cache'}; no report (--score-only)")
    else:
        say(f"wrote {outcome.written[0]} and {', '.join(p.name for p in outcome.written[1:])}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: ``swarm-eval`` (returns the exit code)."""
    return run_cli("swarm-eval", run, argv, user_errors=(EvalConfigError,),
                   interrupted="rerun the same command; finished runs are cached")


if __name__ == "__main__":
    sys.exit(main())
