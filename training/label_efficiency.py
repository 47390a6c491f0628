"""The label-efficiency experiment, resumable: data -> stage 0 -> stage 1 (both methods per seed) ->
evaluation, each step by the other CLIs' ``main(argv)`` (``swarm-experiment label-efficiency``).

Layout: ``ROOT/data``, ``ROOT/stage0``, ``ROOT/runs/<method>-seed<S>``, ``ROOT/eval``,
``ROOT/experiment.json`` (the locked settings the artefacts were made with) and
``ROOT/timings.jsonl`` (one line per finished step). A rerun skips every finished artefact and
refuses (one-line ``UsageError``) settings other than those ``experiment.json`` records.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from swarm_common.atomic import atomic_write_text
from swarm_common.cli import UsageError
from swarm_common.one_line import first_line
from training.config import METHODS

PROG = "swarm-experiment"
SETTINGS_FILE = "experiment.json"
# The settings that decide what ROOT's artefacts are: data, stage 0 and every run depend on them.
# Seeds only name run folders (each run is a function of these and its seed), so they may differ
# between invocations; so may --jobs, which sets each run's torch thread count (cpu_count // jobs,
# recorded per epoch in log.jsonl): float32 reductions split by thread, so runs made at other
# counts agree to rounding (Future-Recon's weights ~1e-7), not bitwise.
LOCKED_SETTINGS = ("experiment", "preset", "data_seed", "stage0_seed")
_FLAGS = {"experiment": "experiment", "preset": "--preset", "data_seed": "--data-seed", "stage0_seed": "--stage0-seed"}
# Config overrides of the training steps, locked too: the changed fields as JSON values
# (``{"epochs": 100}``). Records written before overrides existed lack them, which means none.
OVERRIDE_SETTINGS = {"stage0_overrides": ("stage0", "--stage0-set"), "stage1_overrides": ("stage1", "--stage1-set")}
# Fields the experiment sets itself for every step of a stage, with the flag that does.
_PINNED_FIELDS = {"stage0": {"seed": "--stage0-seed"},
                  "stage1": {"seed": "--seeds / --seed-offset", "method": "the experiment (it runs both methods)"}}


@dataclass(frozen=True)
class LabelEfficiencyRequest:
    """One ``swarm-experiment label-efficiency`` invocation (its flags, as parsed)."""

    seeds: int  # number of stage-1 outer seeds K
    out: str  # experiment root folder
    preset: str = "paper"
    seed_offset: int = 0  # first stage-1 seed
    stage0_seed: int = 0
    data_seed: int = 0
    jobs: int = 1  # stage-1 trainings side by side as child processes
    progress: bool = True  # progress bars from the steps
    stage0_set: tuple[str, ...] = ()  # KEY=VALUE overrides of the stage-0 config
    stage1_set: tuple[str, ...] = ()  # KEY=VALUE overrides of every stage-1 config
    step_flags: tuple[str, ...] = ()  # -v / -q, handed on to every step
    evaluate: bool = True  # False: stop after stage 1 (an experiment that only needs the trained runs)


def run_dir(root: Path, method: str, seed: int) -> Path:
    """``ROOT/runs/<method>-seed<S>``."""
    return root / "runs" / f"{method}-seed{seed}"


def _run_finished(path: Path) -> bool:
    return (path / "deploy.pt").is_file() and (path / "config.json").is_file()


def override_assignments(overrides: dict) -> list[str]:
    """``{"epochs": 100}`` -> ``["epochs=100"]``: recorded overrides as ``--set`` arguments."""
    from training.config import set_text

    return [f"{key}={set_text(value)}" for key, value in sorted(overrides.items())]


def resolve_overrides(preset_name: str, stage: str, assignments: Sequence[str]) -> dict:
    """The fields that ``KEY=VALUE`` ``assignments`` change in ``stage``'s preset, as JSON values
    (validated like ``swarm-train --set``; a no-op such as the default value drops out)."""
    from training.config import ConfigError, config_to_dict, preset as train_preset

    flag = OVERRIDE_SETTINGS[f"{stage}_overrides"][1]
    for item in assignments:
        key = item.partition("=")[0].strip()
        if key in _PINNED_FIELDS[stage]:
            raise UsageError(f"{PROG}: error: {flag} {key}=...: {key} is set by {_PINNED_FIELDS[stage][key]}")
    base = train_preset(preset_name, stage)
    try:
        changed = base.with_overrides(list(assignments))
    except ConfigError as exc:
        raise UsageError(f"{PROG}: error: {flag}: {exc}") from None
    before, after = config_to_dict(base), config_to_dict(changed)
    return {key: after[key] for key in sorted(after) if after[key] != before[key]}


def _describe(settings: dict) -> str:
    """``--preset smoke --data-seed 0 --stage0-seed 0 --stage1-set epochs=100`` (the locked
    settings as flags)."""
    flags = [f"{_FLAGS[k]} {settings[k]}" for k in LOCKED_SETTINGS if k != "experiment"]
    for key, (_, flag) in OVERRIDE_SETTINGS.items():
        flags += [f"{flag} {item}" for item in override_assignments(settings.get(key, {}))]
    return " ".join(flags)


def _infer_settings(root: Path) -> dict:
    """What the artefacts of a ROOT without ``experiment.json`` (made before it existed) say about
    the locked settings; a setting they do not reveal is left out."""
    from training.config import config_to_dict, preset as train_preset
    from training.data.config import preset_of

    found: dict = {}
    data_cfg = _read_config(root / "data" / "manifest.json")
    if isinstance(data_cfg, dict) and isinstance(data_cfg.get("seed"), int):
        found["data_seed"] = data_cfg["seed"]
        if (name := preset_of(data_cfg)) is not None:
            found["preset"] = name
    stage0_cfg = _read_config(root / "stage0" / "stage0_config.json")
    if isinstance(stage0_cfg, dict) and isinstance(stage0_cfg.get("seed"), int):
        found["stage0_seed"] = stage0_cfg["seed"]
        # Older checkpoints may lack newer fields: compare the fields both know.
        for name in ("paper", "paper-v1", "smoke"):
            expected = config_to_dict(train_preset(name, "stage0"))
            if all(expected[k] == v for k, v in stage0_cfg.items() if k in expected and k != "seed"):
                found.setdefault("stage0_preset", name)
    return found


def _check_settings(root: Path, settings: dict, seeds: Sequence[int]) -> None:
    """Refuse a rerun into ``root`` whose locked settings differ from what made its artefacts, then
    record them (and the union of the seeds run so far) in ``ROOT/experiment.json``."""
    path = root / SETTINGS_FILE
    if root.exists() and not root.is_dir():
        raise UsageError(f"{PROG}: error: --out {root} exists and is not a folder")
    if path.exists():
        try:
            recorded = json.loads(path.read_text())
            if not isinstance(recorded, dict) or any(k not in recorded for k in LOCKED_SETTINGS):
                raise ValueError("not a settings record")
        except (OSError, ValueError) as exc:
            raise UsageError(f"{PROG}: error: {path} is unreadable ({first_line(exc, limit=100)}); "
                             f"restore it or use a new --out") from None
        if any(recorded[k] != settings[k] for k in LOCKED_SETTINGS) or any(
                recorded.get(k, {}) != settings[k] for k in OVERRIDE_SETTINGS):
            raise UsageError(f"{PROG}: error: {root} was made with {_describe(recorded)} ({path}), not "
                             f"{_describe(settings)}: use a new --out for other settings")
    else:
        recorded = dict(settings)
        found = _infer_settings(root) if root.is_dir() else {}
        for key, where in (("preset", "data"), ("data_seed", "data"), ("stage0_seed", "stage0"),
                           ("stage0_preset", "stage0")):
            want = settings["preset" if key == "stage0_preset" else key]
            if key in found and found[key] != want:
                flag = _FLAGS["preset" if key == "stage0_preset" else key]
                raise UsageError(f"{PROG}: error: {root / where} was made with {flag} {found[key]}, not "
                                 f"{flag} {want}: use a new --out for other settings")
        recorded["seeds"] = []
    _check_finished_artefacts(root, settings, seeds)
    merged = sorted({*recorded.get("seeds", []), *seeds})
    if path.exists() and merged == recorded.get("seeds"):
        return  # unchanged: a plain rerun rewrites nothing
    record = {**{k: settings[k] for k in LOCKED_SETTINGS}, **{k: settings[k] for k in OVERRIDE_SETTINGS},
              "seeds": merged}
    atomic_write_text(path, json.dumps(record, indent=1) + "\n")


def _read_config(path: Path) -> dict | None:
    """The ``config`` mapping of a ``config.json``, ``stage0_config.json`` or data ``manifest.json``;
    None if there is none."""
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    config = record.get("config") if isinstance(record, dict) else None
    return config if isinstance(config, dict) else None


def _check_finished_artefacts(root: Path, settings: dict, seeds: Sequence[int]) -> None:
    """Refuse a finished stage 0 or stage-1 run of this invocation whose recorded config is not
    what this experiment trains (made with other settings, by an older version, or copied in):
    it would be skipped as done. Fields a record predates are not compared; a record that cannot
    be read is left to the step itself."""
    from training.config import config_to_dict, preset as train_preset

    def expected(stage: str, **fields) -> dict:
        return {**config_to_dict(train_preset(settings["preset"], stage)), **settings[f"{stage}_overrides"], **fields}

    def refuse_if_other(where: Path, recorded: dict | None, want: dict) -> None:
        other = [f"{key} = {recorded[key]!r} (this experiment: {want[key]!r})"
                 for key in want if key in (recorded or {}) and recorded[key] != want[key]]
        if other:
            raise UsageError(f"{PROG}: error: {where} was trained with {', '.join(other[:3])}: use a new --out "
                             f"for other settings, or remove it to retrain it")

    if (root / "stage0" / "stage0.pt").is_file():
        refuse_if_other(root / "stage0", _read_config(root / "stage0" / "stage0_config.json"),
                        expected("stage0", seed=settings["stage0_seed"]))
    for seed in seeds:
        for method in METHODS:
            run = run_dir(root, method, seed)
            if _run_finished(run):
                refuse_if_other(run, _read_config(run / "config.json"), expected("stage1", seed=seed, method=method))


def _check_seeds(preset_name: str, data_seed: int, stage0_seed: int, seeds: Sequence[int]) -> None:
    """Refuse, before ``experiment.json`` records them, seeds that a step's own config would refuse
    (a rerun with a corrected seed would otherwise be refused as another experiment)."""
    from training.config import preset as train_preset
    from training.data.config import preset as data_preset

    checks = [("--data-seed", data_seed, lambda: dataclasses.replace(data_preset(preset_name), seed=data_seed).validate()),
              ("--stage0-seed", stage0_seed, lambda: train_preset(preset_name, "stage0").replace(seed=stage0_seed))]
    checks += [("--seed-offset / --seeds", seed, lambda seed=seed: train_preset(preset_name, "stage1").replace(seed=seed))
               for seed in (min(seeds), max(seeds))]
    for flag, value, check in checks:
        try:
            check()
        except ValueError as exc:  # both config modules raise one-line ConfigErrors (ValueError)
            raise UsageError(f"{PROG}: error: {flag}: seed {value} is refused ({first_line(exc)})") from None


def _log_timing(root: Path, row: dict) -> None:
    """Append one finished step's time to ``ROOT/timings.jsonl`` at once (a later kill keeps it)."""
    with (root / "timings.jsonl").open("a") as handle:
        handle.write(json.dumps(row) + "\n")


def _eval_up_to_date(eval_dir: Path, runs: Sequence[Path], preset_name: str) -> bool:
    """True when ``results.json`` covers exactly these runs (current ``deploy.pt``) under this preset
    and has the quantity views and oracle rows (older reports are rewritten from the score cache)."""
    from training.checkpointing import file_sha256
    from training.eval.pipeline import EvalConfig, preset

    try:
        results = json.loads((eval_dir / "results.json").read_text())
        recorded = {meta["path"]: meta["deploy_sha256"] for meta in results["runs"].values()}
        # via the config class: a field added since reads as its default (the report stays valid)
        same_config = EvalConfig.from_dict(results["config"]) == preset(preset_name)
        same_config &= "quantity_views" in results and "oracle" in results
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False
    current = {str(p.resolve()): file_sha256(p / "deploy.pt") for p in runs}
    reports = ("table.md", "learning_curve.png", "auc_reduction.png", "seed_effects.png")
    return same_config and recorded == current and all((eval_dir / name).is_file() for name in reports)


def _train_in_parallel(training: list[tuple[str, bool, list[str], Path]], jobs: int,
                       say: Callable[[str], None], log: Callable[[dict], None] = lambda row: None) -> list[dict]:
    """Unfinished stage-1 steps as ``jobs`` child processes (``ROOT/runs/<run>.log`` each); ``log``
    gets each child's time as it finishes."""
    from training.parallel_steps import ChildStep, run_child_steps

    threads = _threads_per_run(jobs)
    children = [ChildStep(name, "training.cli_train", (*argv, "--no-progress", "--threads", str(threads)),
                          out.parent / f"{out.name}.log")
                for name, done, argv, out in training if not done]
    for name, done, _, _ in training:
        if done:
            say(f"{name}: done earlier, skipped")
    if not children:
        return []
    say(f"{len(children)} stage-1 run(s), {jobs} at a time, {threads} thread(s) each")
    started = time.perf_counter()
    codes = run_child_steps(children, jobs, say,
                            finished=lambda name, seconds: log({"step": name, "seconds": round(seconds, 2), "jobs": jobs}))
    failed = [name for name, code in codes.items() if code != 0]
    if failed or len(codes) < len(children):
        first = failed[0] if failed else "a stage-1 step"
        raise UsageError(f"{PROG}: error: step '{first}' failed (see its log; fix it and rerun: finished "
                         f"steps are kept, unfinished runs resume)", code=codes.get(first, 2) or 2)
    return [{"step": f"{len(children)} stage-1 runs, {jobs} jobs", "seconds": round(time.perf_counter() - started, 2)}]


def _threads_per_run(jobs: int) -> int:
    """Torch threads of each training step when ``jobs`` run side by side: the cores, shared."""
    return max(1, (os.cpu_count() or 1) // jobs)


def label_efficiency(args: LabelEfficiencyRequest, say: Callable[[str], None]) -> int:
    """Run (or resume) the label-efficiency experiment; returns 0 or the failing step's exit code."""
    from training import cli_data, cli_eval, cli_train

    if args.seeds < 1:
        raise UsageError(f"{PROG}: error: --seeds must be >= 1, got {args.seeds}")
    if args.jobs < 1:
        raise UsageError(f"{PROG}: error: --jobs must be >= 1, got {args.jobs}")
    if args.seed_offset < 0:
        raise UsageError(f"{PROG}: error: --seed-offset must be >= 0, got {args.seed_offset}")
    root = Path(args.out)
    data, stage0_dir, eval_dir = root / "data", root / "stage0", root / "eval"
    seeds = list(range(args.seed_offset, args.seed_offset + args.seeds))
    _check_seeds(args.preset, args.data_seed, args.stage0_seed, seeds)
    overrides = {f"{stage}_overrides": resolve_overrides(args.preset, stage, getattr(args, f"{stage}_set"))
                 for stage in ("stage0", "stage1")}
    _check_settings(root, {"experiment": "label-efficiency", "preset": args.preset, "data_seed": args.data_seed,
                           "stage0_seed": args.stage0_seed, **overrides}, seeds)
    sets = {stage: [arg for item in override_assignments(overrides[f"{stage}_overrides"]) for arg in ("--set", item)]
            for stage in ("stage0", "stage1")}
    log = lambda row: _log_timing(root, row)  # noqa: E731
    quiet = [*([] if args.progress else ["--no-progress"]), *args.step_flags]
    alone = ["--threads", str(_threads_per_run(1))]  # a step run in this process, one at a time
    steps: list[tuple[str, bool, Callable[[], int]]] = [
        ("dataset", (data / "manifest.json").is_file(),
         lambda: cli_data.main(["--preset", args.preset, "--out", str(data), "--seed", str(args.data_seed),
                                *(["--force"] if data.exists() else []), *quiet])),
        ("stage 0", (stage0_dir / "stage0.pt").is_file(),
         lambda: cli_train.main(["stage0", "--preset", args.preset, "--data", str(data), "--out",
                                 str(stage0_dir), "--seed", str(args.stage0_seed), *sets["stage0"], *alone,
                                 *quiet])),
    ]
    training: list[tuple[str, bool, list[str], Path]] = []  # name, finished, swarm-train argv, run folder
    for seed in seeds:
        for method in METHODS:
            out = run_dir(root, method, seed)
            training.append((f"stage 1 {method} seed {seed}", _run_finished(out),
                             ["stage1", "--preset", args.preset, "--data", str(data), "--stage0",
                              str(stage0_dir / "stage0.pt"), "--method", method, "--seed", str(seed),
                              "--out", str(out), *sets["stage1"], *args.step_flags], out))
    if args.jobs == 1:
        no_bars = [] if args.progress else ["--no-progress"]  # argv holds the step flags already
        steps += [(name, done, lambda argv=argv: cli_train.main([*argv, *alone, *no_bars]))
                  for name, done, argv, _ in training]
    runs = [run_dir(root, m, s) for s in seeds for m in METHODS]
    total = len(steps) + (len(training) if args.jobs > 1 else 0) + 1
    for i, (name, done, action) in enumerate(steps, start=1):
        if done:
            say(f"[{i}/{total}] {name}: done earlier, skipped")
            continue
        say(f"[{i}/{total}] {name}: running")
        start = time.perf_counter()
        code = action()
        elapsed = time.perf_counter() - start
        if code != 0:
            raise UsageError(f"{PROG}: error: step '{name}' failed with exit code {code} "
                             f"(fix it and rerun; finished steps are kept)", code=code)
        log({"step": name, "seconds": round(elapsed, 2)})
        say(f"[{i}/{total}] {name}: finished in {elapsed:.1f} s")
    if args.jobs > 1:
        for row in _train_in_parallel(training, args.jobs, say, log):
            log(row)
    if not args.evaluate:
        say(f"[{total}/{total}] evaluation: not requested, skipped")
        return 0
    if _eval_up_to_date(eval_dir, runs, args.preset):
        say(f"[{total}/{total}] evaluation: up to date, skipped")
    else:
        say(f"[{total}/{total}] evaluation: running")
        start = time.perf_counter()
        code = cli_eval.main(["--data", str(data), "--runs", *map(str, runs), "--out", str(eval_dir),
                              "--preset", args.preset, *quiet])
        if code != 0:
            raise UsageError(f"{PROG}: error: step 'evaluation' failed with exit code {code}", code=code)
        elapsed = time.perf_counter() - start
        log({"step": "evaluation", "seconds": round(elapsed, 2)})
        say(f"[{total}/{total}] evaluation: finished in {elapsed:.1f} s")
    say(f"results: {eval_dir / 'results.json'}, table: {eval_dir / 'table.md'}")
    return 0


__all__ = ["LabelEfficiencyRequest", "label_efficiency", "run_dir", "resolve_overrides", "override_assignments",
           "PROG", "SETTINGS_FILE", "LOCKED_SETTINGS", "OVERRIDE_SETTINGS"]
