"""An experiment that builds on a cohort (a label-efficiency root: data, stage 0, stage-1 runs per
seed and method): the cohort's world, its completeness, and the settings lock of the experiment root."""
from __future__ import annotations

import json
from pathlib import Path

from swarm_common.atomic import atomic_write_text
from swarm_common.cli import UsageError
from training.config import METHODS
from training.label_efficiency import PROG, run_dir

SETTINGS_FILE = "experiment.json"
_LEGACY_WORLD = "v1"  # a cohort dataset manifest without a world was made in v1


def cohort_world(cohort: Path) -> str:
    """The world of a label-efficiency root's dataset (v1 for a manifest that names none)."""
    for manifest in (cohort / "data" / "manifest.json", cohort / "data_manifest.json"):
        if manifest.is_file():
            config = json.loads(manifest.read_text()).get("config", {})
            return str(config.get("world") or _LEGACY_WORLD)
    raise UsageError(f"{PROG}: error: {cohort} has no dataset manifest (data/manifest.json or data_manifest.json)")


def check_cohort(cohort: Path, seeds: list[int]) -> None:
    """The cohort's stage-0 checkpoint and both methods' deploy.pt for every seed exist (UsageError)."""
    missing = [str(p) for p in [cohort / "stage0" / "stage0.pt",
                                *(run_dir(cohort, m, s) / "deploy.pt" for s in seeds for m in METHODS)]
               if not p.is_file()]
    if missing:
        raise UsageError(f"{PROG}: error: the cohort lacks {len(missing)} file(s), e.g. {missing[0]}; train them with "
                         f"swarm-experiment label-efficiency --out {cohort} --seeds ... (or omit --cohort)")


def lock_settings(root: Path, settings: dict) -> None:
    """Record an experiment's settings in ROOT/experiment.json; a rerun with others is refused."""
    path = root / SETTINGS_FILE
    if path.is_file():
        recorded = json.loads(path.read_text())
        if recorded != settings:
            changed = sorted(k for k in set(recorded) | set(settings) if recorded.get(k) != settings.get(k))
            raise UsageError(f"{PROG}: error: {root} was made with other settings ({', '.join(changed)}: "
                             f"{', '.join(f'{k}={recorded.get(k)!r}' for k in changed)}); use another --out")
        return
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(settings, indent=1) + "\n")


__all__ = ["SETTINGS_FILE", "check_cohort", "cohort_world", "lock_settings"]
