"""The stage-1 run folders an evaluation reads: what each records, the checks that pair them, and
their deployed agents. Every problem is a one-line ``UsageError`` (``swarm-eval`` exits 2)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from swarm_common.cli import UsageError
from swarm_common.one_line import first_line
from training.config import stage1_deviations
from training.eval.cohort import ScoredRun, pair_runs
from training.eval.pipeline import EvalConfigError

# Where a run records the stage-0 checkpoint it was trained from (sha256 of RUN's --stage0 file).
STAGE0_KEYS = ("stage0_sha256", "stage0_checkpoint_sha256")
MANIFEST_KEY = "dataset_manifest_sha256"


@dataclass
class RunRecord:
    """What evaluation needs to know about one stage-1 run folder."""

    run_id: str
    path: Path
    method: str
    seed: int
    deploy_sha256: str
    manifest_sha256: str | None
    stage0_sha256: str | None
    max_horizon: int = 4  # the agent's furthest horizon: decides which windows predict_episode scores
    # How its stage-1 config departs from the paper preset ("epochs = 100 (paper: 50)").
    training_deviations: tuple[str, ...] = ()
    # What deploy.pt's own meta records about its training data and stage 0 (None: an older export
    # without the key); check_runs holds config.json to it.
    deploy_manifest_sha256: str | None = None
    deploy_stage0_sha256: str | None = None


def _find(record: dict[str, Any], keys: Sequence[str]) -> Any:
    """First of ``keys`` at the top level or under a nested ``config`` / ``meta`` mapping."""
    for scope in (record, record.get("config"), record.get("meta")):
        if isinstance(scope, dict):
            for key in keys:
                if scope.get(key) is not None:
                    return scope[key]
    return None


def read_run(path: Path) -> RunRecord:
    """Read ``RUN/config.json`` and hash ``RUN/deploy.pt``; ``UsageError`` if unusable."""
    from training.checkpointing import file_sha256

    if not path.is_dir():
        raise UsageError(f"swarm-eval: error: run {path} is not a folder")
    config_path, deploy_path = path / "config.json", path / "deploy.pt"
    for needed in (config_path, deploy_path):
        if not needed.is_file():
            raise UsageError(f"swarm-eval: error: run {path} has no {needed.name} (not a finished stage-1 run)")
    try:
        record = json.loads(config_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UsageError(f"swarm-eval: error: {config_path} is not valid JSON ({exc})") from None
    if not isinstance(record, dict):
        raise UsageError(f"swarm-eval: error: {config_path} is not a JSON object")
    method, seed = _find(record, ("method",)), _find(record, ("seed",))
    if not isinstance(method, str) or isinstance(seed, bool) or not isinstance(seed, int):
        raise UsageError(f"swarm-eval: error: {config_path} records no stage-1 method and seed")
    meta, horizons = _deploy_meta(deploy_path)
    # Pairing is by (method, seed): an edited or copied config.json must not relabel a checkpoint.
    for name, recorded in (("method", method), ("seed", seed)):
        own = meta.get(name)
        if own is not None and own != recorded:
            raise UsageError(f"swarm-eval: error: run {path}: config.json says {name} {recorded!r} but deploy.pt "
                             f"was trained with {name} {own!r}; refusing a mislabelled run")
    return RunRecord(run_id=path.resolve().name, path=path, method=method, seed=seed,
                     deploy_sha256=file_sha256(deploy_path),
                     manifest_sha256=_find(record, (MANIFEST_KEY,)),
                     stage0_sha256=_find(record, STAGE0_KEYS),
                     max_horizon=max(horizons) if horizons else 4,
                     training_deviations=tuple(stage1_deviations(record["config"]))
                     if isinstance(record.get("config"), dict) else (),
                     deploy_manifest_sha256=_find(meta, (MANIFEST_KEY,)),
                     deploy_stage0_sha256=_find(meta, STAGE0_KEYS))


def _deploy_meta(deploy_path: Path) -> tuple[dict[str, Any], list[int]]:
    """``(meta, horizons)`` of a deployment checkpoint (``Agent.load_meta`` and its agent config, one
    read); a file ``agents`` rejects is a one-line ``UsageError``."""
    from agents.checkpoint import load_deploy

    try:
        payload = load_deploy(deploy_path)  # what Agent.load_meta reads, plus the agent config
        meta, horizons = payload["meta"], list(payload["agent_config"].get("horizons") or ())
        if not isinstance(meta, dict) or not all(isinstance(h, int) for h in horizons):
            raise ValueError("malformed meta or agent_config")
    except Exception as exc:  # load_deploy raises one-line CheckpointErrors; anything else is a bad file too
        raise UsageError(f"swarm-eval: error: cannot load {deploy_path}: {first_line(exc)}") from None
    return meta, horizons


def load_agent(record: RunRecord):
    """The run's deployed agent; a wrong or corrupt checkpoint is a one-line ``UsageError``."""
    from agents import Agent

    try:
        agent = Agent.load(record.path / "deploy.pt")
    except Exception as exc:  # Agent.load raises its own one-line errors; any failure is a bad file
        raise UsageError(f"swarm-eval: error: cannot load {record.path / 'deploy.pt'}: {first_line(exc)}") from None
    return agent


def check_runs(records: Sequence[RunRecord], manifest_sha256: str, *, paired: bool = True) -> None:
    """Refuse duplicate ids, dataset mismatches, (``paired``) pairs that do not share a stage-0
    encoder, and runs whose deploy.pt was trained on another dataset or stage 0 than config.json says."""
    ids = [r.run_id for r in records]
    if len(set(ids)) != len(ids):
        raise UsageError(f"swarm-eval: error: run folder names must be distinct, got {ids}")
    for r in records:
        if r.manifest_sha256 is None:
            raise UsageError(f"swarm-eval: error: run {r.path} records no {MANIFEST_KEY}")
        if r.manifest_sha256 != manifest_sha256:
            raise UsageError(f"swarm-eval: error: run {r.path} was trained on dataset {r.manifest_sha256[:12]}..., "
                             f"not this dataset ({manifest_sha256[:12]}...)")
        if r.stage0_sha256 is None:
            raise UsageError(f"swarm-eval: error: run {r.path} records no stage-0 checkpoint sha256 "
                             f"({' / '.join(STAGE0_KEYS)})")
    if paired:
        _check_pairs(records)
    for r in records:
        _check_deploy_provenance(r)


def _check_deploy_provenance(r: RunRecord) -> None:
    """config.json's dataset and stage-0 hashes (which every check above reads) must be the ones
    deploy.pt's meta records: a deploy.pt swapped in from a run on another dataset or stage 0 would
    otherwise be scored as this run. Keys the meta lacks (older exports) are not compared."""
    for name, recorded, own in (("dataset", r.manifest_sha256, r.deploy_manifest_sha256),
                                ("stage-0 checkpoint", r.stage0_sha256, r.deploy_stage0_sha256)):
        if own is not None and own != recorded:
            raise UsageError(f"swarm-eval: error: run {r.path}: config.json says {name} {_short(recorded)} but "
                             f"deploy.pt was trained with {name} {_short(own)}; refusing a mislabelled run")


def _short(value: Any) -> str:
    """``value`` for an error line: a string (a sha256) cut to its first 12 characters."""
    return f"{value[:12]}..." if isinstance(value, str) and len(value) > 12 else repr(value)


def _check_pairs(records: Sequence[RunRecord]) -> None:
    """Refuse paired runs that predict up to different horizons or whose seed's two runs record
    different stage-0 checkpoints."""
    horizons = sorted({r.max_horizon for r in records})
    if len(horizons) > 1:  # predict_episode's last window is T-1-max_horizon: the runs would score different frames
        raise UsageError(f"swarm-eval: error: the runs predict up to different horizons ({horizons}), so they are "
                         f"scored on different windows and cannot be compared")
    stub = [ScoredRun(r.run_id, r.method, r.seed, scores=None) for r in records]  # type: ignore[arg-type]
    by_id = {r.run_id: r for r in records}
    try:
        pairs = pair_runs(stub)
    except EvalConfigError as exc:
        raise UsageError(f"swarm-eval: error: {exc}") from None
    for seed, ref, cand in pairs:
        a, b = by_id[ref.run_id], by_id[cand.run_id]
        if a.stage0_sha256 != b.stage0_sha256:
            raise UsageError(f"swarm-eval: error: seed {seed}: {a.run_id} and {b.run_id} use different stage-0 "
                             f"encoders ({a.stage0_sha256[:12]}... vs {b.stage0_sha256[:12]}...)")


def training_deviations(records: Sequence[RunRecord]) -> list[str]:
    """The runs' departures from the paper's stage-1 preset, for the report's protocol line: one
    entry per field when every run shares them, else one entry per run that has any."""
    distinct = {r.training_deviations for r in records}
    if distinct == {()}:
        return []
    if len(distinct) == 1:
        return [f"stage-1 training {item}" for item in records[0].training_deviations]
    return [f"stage-1 training of {r.run_id}: {', '.join(r.training_deviations)}"
            for r in records if r.training_deviations]
