"""Every training run committed under results/ is self-consistent: its deployed weights load, and
they are the epoch its own log selects, trained with the config it records, on the committed
cohort's data and stage-0 encoder. A run folder assembled from two different runs fails here."""
import hashlib
import json
from pathlib import Path

import pytest

from agents import Agent
from agents.checkpoint import load_deploy
from training.selection import select_epoch

RESULTS = Path(__file__).resolve().parents[1] / "results"
RUNS = sorted(path.parent for path in RESULTS.rglob("deploy.pt"))
STAGE0 = RESULTS / "replication" / "stage0" / "stage0.pt"  # world v1's, which runs outside a cohort folder used


def test_results_hold_runs():
    assert len(RUNS) >= 24, RUNS  # the replication cohort alone has 24


def _cohort_stage0(run: Path) -> Path:
    """The stage 0 of the cohort folder a run lies in (``COHORT/stage0/stage0.pt``), else world v1's."""
    for folder in run.parents:
        if folder == RESULTS:
            break
        if (folder / "stage0" / "stage0.pt").is_file():
            return folder / "stage0" / "stage0.pt"
    return STAGE0


@pytest.mark.parametrize("run", RUNS, ids=lambda run: str(run.relative_to(RESULTS)))
def test_committed_run_is_consistent(run: Path):
    stage0_sha256 = hashlib.sha256(_cohort_stage0(run).read_bytes()).hexdigest()
    Agent.load(run / "deploy.pt")  # strict: deployed parameters only, every one present
    meta = load_deploy(run / "deploy.pt")["meta"]
    records = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    config = json.loads((run / "config.json").read_text())
    # The replication's deploy files predate the config in their metadata; its config.json has it.
    trained = meta.get("training_config", config["config"])
    assert len(records) == trained["epochs"] == config["config"]["epochs"]
    assert [r["epoch"] for r in records] == list(range(trained["epochs"]))
    assert meta["epoch"] == select_epoch(records)
    assert meta["selection_loss"] == records[meta["epoch"]]["selection_loss"]
    assert (meta["method"], meta["seed"]) == (trained["method"], trained["seed"])
    assert all((r["method"], r["seed"]) == (meta["method"], meta["seed"]) for r in records)
    # Fields added to the config later read as their old value in runs written before them.
    assert {**trained, **config["config"]} == trained
    assert meta["dataset_manifest_sha256"] == config["dataset_manifest_sha256"]
    assert meta["stage0_sha256"] == config["stage0_sha256"] == stage0_sha256
