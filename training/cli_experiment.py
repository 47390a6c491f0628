"""``swarm-experiment``: the whole label-efficiency replication, resumable.

    swarm-experiment label-efficiency --seeds K --preset paper|smoke --out ROOT
                     [--seed-offset S] [--stage0-seed S0] [--data-seed D] [--jobs J] [--no-progress]
                     [--stage0-set KEY=VALUE ...] [--stage1-set KEY=VALUE ...]

Runs data -> stage 0 -> stage 1 (CS-JEPA and Future-Recon per seed) -> evaluation by calling the
other CLIs' ``main(argv)``.  Layout: ``ROOT/data``, ``ROOT/stage0``, ``ROOT/runs/<method>-seed<S>``,
``ROOT/eval``, ``ROOT/experiment.json`` (the settings the artefacts were made with) and
``ROOT/timings.jsonl`` (one line per finished step, appended as it finishes).  A rerun skips every
finished artefact (dataset with a manifest, ``stage0.pt``, run folders with ``deploy.pt`` +
``config.json``, an evaluation whose runs are unchanged); unfinished training steps are re-invoked
and resume from their own ``last.pt``.  ``--stage0-set`` / ``--stage1-set`` override fields of the
stage-0 config / of every stage-1 run's config (``swarm-train --set``), e.g. ``--stage1-set
epochs=100``.  A rerun with another ``--preset``, ``--data-seed``, ``--stage0-seed`` or other
overrides than ``experiment.json`` records is refused (one line, exit 2): the finished artefacts
would be reused under the wrong settings.  Other seeds and ``--jobs`` may change.
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from swarm_common.cli import OneLineParser, run_cli
from training.label_efficiency import PROG, LabelEfficiencyRequest, label_efficiency


def build_parser() -> argparse.ArgumentParser:
    """The ``swarm-experiment`` argument parser."""
    p = OneLineParser(prog=PROG, description="end-to-end experiments")
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    le = sub.add_parser("label-efficiency", help="data -> stage 0 -> stage 1 (both methods) -> eval")
    le.add_argument("--seeds", type=int, required=True, help="number of stage-1 outer seeds K")
    le.add_argument("--seed-offset", type=int, default=0, help="first stage-1 seed (seeds offset..offset+K-1)")
    le.add_argument("--preset", choices=("paper", "smoke"), default="paper", help="preset of every step")
    le.add_argument("--out", required=True, help="experiment root folder")
    le.add_argument("--stage0-seed", type=int, default=0, help="seed of the shared stage-0 encoder")
    le.add_argument("--data-seed", type=int, default=0, help="dataset base seed")
    le.add_argument("--no-progress", action="store_true", help="no progress bars from the steps")
    le.add_argument("--jobs", type=int, default=1,
                    help="stage-1 trainings run side by side as child processes, each with "
                         "cpu_count // jobs torch threads (default 1: one at a time, in this process)")
    for stage, flag in (("stage0", "--stage0-set"), ("stage1", "--stage1-set")):
        le.add_argument(flag, dest=f"{stage}_set", action="append", default=[], metavar="KEY=VALUE",
                        help=f"override a {stage} config field of the experiment's {stage} training "
                             f"(repeatable; swarm-train's --set, e.g. {flag} epochs=100)")
    return p


def run(argv: Sequence[str] | None) -> int:
    """Parse ``argv`` and run the chosen experiment."""
    args = build_parser().parse_args(argv)
    say = lambda msg: print(f"[{PROG}] {msg}", file=sys.stderr, flush=True)  # noqa: E731
    request = LabelEfficiencyRequest(
        seeds=args.seeds, out=args.out, preset=args.preset, seed_offset=args.seed_offset,
        stage0_seed=args.stage0_seed, data_seed=args.data_seed, jobs=args.jobs, progress=not args.no_progress,
        stage0_set=tuple(args.stage0_set), stage1_set=tuple(args.stage1_set))
    return label_efficiency(request, say)


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: ``swarm-experiment`` (returns the exit code)."""
    return run_cli(PROG, run, argv)


if __name__ == "__main__":
    sys.exit(main())
