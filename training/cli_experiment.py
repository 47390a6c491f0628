"""``swarm-experiment``: the whole label-efficiency replication, resumable.

    swarm-experiment label-efficiency --seeds K --preset paper|paper-v1|smoke --out ROOT
                     [--seed-offset S] [--stage0-seed S0] [--data-seed D] [--jobs J] [--no-progress]
                     [--set stage0.KEY=VALUE ...] [--set stage1.KEY=VALUE ...] [-v | -q]

Runs data -> stage 0 -> stage 1 (CS-JEPA and Future-Recon per seed) -> evaluation by calling the
other CLIs' ``main(argv)``.  Layout: ``ROOT/data``, ``ROOT/stage0``, ``ROOT/runs/<method>-seed<S>``,
``ROOT/eval``, ``ROOT/experiment.json`` (the settings the artefacts were made with) and
``ROOT/timings.jsonl`` (one line per finished step, appended as it finishes).  A rerun skips every
finished artefact (dataset with a manifest, ``stage0.pt``, run folders with ``deploy.pt`` +
``config.json``, an evaluation whose runs are unchanged); unfinished training steps are re-invoked
and resume from their own ``last.pt``.  ``--set stage0.KEY=VALUE`` / ``--set stage1.KEY=VALUE``
(aliases ``--stage0-set KEY=VALUE`` / ``--stage1-set KEY=VALUE``) override fields of the stage-0
config / of every stage-1 run's config (``swarm-train --set``), e.g. ``--set stage1.epochs=100``;
``-v`` / ``-q`` are handed on to every step.  A rerun with another ``--preset``, ``--data-seed``, ``--stage0-seed`` or other
overrides than ``experiment.json`` records is refused (one line, exit 2): the finished artefacts
would be reused under the wrong settings.  Other seeds and ``--jobs`` may change.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Callable, Sequence

from swarm_common.cli import (OneLineParser, UsageError, add_alias, add_set_option, add_verbosity_flags,
                              configure_logging, run_cli, verbosity, verbosity_flags)
from training.label_efficiency import PROG, LabelEfficiencyRequest, label_efficiency

log = logging.getLogger("training.cli_experiment")  # not __name__: that is "__main__" under python -m
STAGES = ("stage0", "stage1")


def build_parser() -> argparse.ArgumentParser:
    """The ``swarm-experiment`` argument parser."""
    p = OneLineParser(prog=PROG, description="end-to-end experiments")
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser, metavar="EXPERIMENT",
                           help="the experiment to run (label-efficiency, value, faults; each has its own --help)")
    le = sub.add_parser("label-efficiency", help="data -> stage 0 -> stage 1 (both methods) -> eval")
    le.add_argument("--seeds", type=int, required=True, help="number of stage-1 outer seeds K")
    le.add_argument("--seed-offset", type=int, default=0, help="first stage-1 seed (seeds offset..offset+K-1)")
    le.add_argument("--preset", choices=("paper", "paper-v1", "smoke"), default="paper",
                    help="preset of every step (paper-v1: world v1's data and 3-epoch stage 0, the committed cohort)")
    le.add_argument("--out", required=True, help="experiment root folder")
    le.add_argument("--stage0-seed", type=int, default=0, help="seed of the shared stage-0 encoder")
    le.add_argument("--data-seed", type=int, default=0, help="dataset base seed")
    le.add_argument("--no-progress", action="store_true", help="no progress bars from the steps")
    le.add_argument("--jobs", type=int, default=1,
                    help="stage-1 trainings run side by side as child processes, each with "
                         "cpu_count // jobs torch threads (default 1: one at a time, in this process)")
    add_set_option(le, what="a training config field of the stage-0 run (stage0.KEY) or of every stage-1 run "
                             "(stage1.KEY), as swarm-train's --set KEY=VALUE", example="stage1.epochs=100")
    for stage in STAGES:
        add_alias(le, f"--{stage}-set", key=lambda text, stage=stage: (stage, text), metavar="KEY=VALUE",
                  shown=f"{stage}.KEY=VALUE", default_text="none",
                  help=f"override a {stage} config field of the experiment's {stage} training (repeatable)")
    add_verbosity_flags(le)
    va = _cohort_experiment_parser(sub, "value", "action-conditioned value estimation on counterfactual branches "
                                   "(Table IV)", seeds="both methods each", preset="branches and conditioning")
    add_set_option(va, what="a field of every run's value config (epochs, batch_size, lr, ridge_alpha, ...)",
                   example="epochs=10")
    add_verbosity_flags(va)
    fa = _cohort_experiment_parser(sub, "faults", "the closed-loop fault matrix through swarm-run (Table V)",
                                   seeds="a planner per method each", preset="matrix and planner")
    fa.add_argument("--jobs", type=int, default=1,
                    help="planners trained side by side as child processes, each with cpu_count // jobs torch "
                         "threads (default 1: one at a time, in this process); the swarm-runs run one at a time")
    add_set_option(fa, what="a field of the matrix settings (robots, conditions, controllers, episodes, steps, seed, "
                            "run_set, trajectory, n_resamples, ...; docs/faults.md)", example="steps=100")
    add_verbosity_flags(fa)
    return p


def stage_overrides(args: argparse.Namespace) -> dict[str, list[str]]:
    """``{"stage0": ["epochs=1"], "stage1": [...]}``: ``--set stage0.KEY=VALUE`` and the
    ``--stage0-set KEY=VALUE`` aliases, as each step's ``swarm-train --set`` items, in order."""
    sets: dict[str, list[str]] = {stage: [] for stage in STAGES}
    for item in args.overrides:
        if item.raw:
            stage, _, key = item.key.partition(".")
            if stage not in sets or not key:
                raise UsageError(f"{PROG}: error: --set {item.key}=...: expected stage0.KEY=VALUE or "
                                 f"stage1.KEY=VALUE (a field of swarm-train's stage-0 or stage-1 config)")
            sets[stage].append(f"{key}={item.value}")
        else:
            sets[item.key].append(item.value)
    return sets


def _cohort_experiment_parser(sub, name: str, summary: str, *, seeds: str, preset: str) -> argparse.ArgumentParser:
    """A subcommand of an experiment on a cohort (value, faults): the flags they share."""
    q = sub.add_parser(name, help=summary)
    q.add_argument("--seeds", type=int, required=True, help=f"number of outer seeds ({seeds}; >= 2)")
    q.add_argument("--seed-offset", type=int, default=0, help="first outer seed")
    q.add_argument("--preset", choices=("paper", "paper-v1", "smoke"), default="paper",
                   help=f"{preset} preset; must match the cohort's world (paper-v1 for world v1)")
    q.add_argument("--out", required=True, help="experiment root folder")
    q.add_argument("--cohort", default=None,
                   help="an existing label-efficiency root with stage0/ and runs/<method>-seed<S>/deploy.pt "
                        "(default: train one in OUT/cohort)")
    q.add_argument("--no-progress", action="store_true", help="no progress bars from the steps")
    return q


def run(argv: Sequence[str] | None) -> int:
    """Parse ``argv`` and run the chosen experiment."""
    args = build_parser().parse_args(argv)
    if args.command == "value":
        return _run_value(args)
    if args.command == "faults":
        return _run_faults(args)
    with configure_logging(PROG, args, ("training",)):
        sets = stage_overrides(args)
        request = LabelEfficiencyRequest(
            seeds=args.seeds, out=args.out, preset=args.preset, seed_offset=args.seed_offset,
            stage0_seed=args.stage0_seed, data_seed=args.data_seed, jobs=args.jobs,
            progress=not args.no_progress and verbosity(args) <= logging.INFO,
            stage0_set=tuple(sets["stage0"]), stage1_set=tuple(sets["stage1"]),
            step_flags=tuple(verbosity_flags(args)))
        log.debug("experiment request: %s", request)
        return label_efficiency(request, log.info)


def _cohort_request_fields(args: argparse.Namespace) -> dict:
    """The request fields every experiment on a cohort shares (value, faults)."""
    return dict(seeds=args.seeds, out=args.out, preset=args.preset, seed_offset=args.seed_offset, cohort=args.cohort,
                progress=not args.no_progress and verbosity(args) <= logging.INFO,
                step_flags=tuple(verbosity_flags(args)))


def _run_request(args: argparse.Namespace, make_request: Callable[[], object], experiment: Callable) -> int:
    with configure_logging(PROG, args, ("training",)):
        request = make_request()
        log.debug("experiment request: %s", request)
        return experiment(request, log.info)


def _run_value(args: argparse.Namespace) -> int:
    from training.value.experiment import ValueRequest, value_experiment

    overrides = tuple(f"{item.key}={item.value}" for item in args.overrides)
    return _run_request(args, lambda: ValueRequest(**_cohort_request_fields(args), value_set=overrides),
                        value_experiment)


def _run_faults(args: argparse.Namespace) -> int:
    from training.faults.experiment import FaultsRequest, faults_experiment

    overrides = tuple(f"{item.key}={item.value}" for item in args.overrides)
    return _run_request(args, lambda: FaultsRequest(**_cohort_request_fields(args), jobs=args.jobs,
                                                    faults_set=overrides), faults_experiment)


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: ``swarm-experiment`` (returns the exit code)."""
    return run_cli(PROG, run, argv)


if __name__ == "__main__":
    sys.exit(main())
