"""The committed world-v2 cohort (results/replication-v2) stays continuable and is what it says:
its data regenerates from `swarm-data --preset paper`, its stage 0 is the paper preset's plateau
schedule, every committed run names that data and that stage 0, and the committed evaluation scores
every committed seed that has both methods' runs."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from training.config import METHODS
from training.label_efficiency import run_dir

COHORT = Path(__file__).resolve().parents[1] / "results" / "replication-v2"
MANIFEST = COHORT / "data_manifest.json"
STAGE0 = COHORT / "stage0"


def _content_sha256() -> str:
    return json.loads(MANIFEST.read_text())["content_sha256"]


def _runs() -> list[Path]:
    return sorted(path for path in (COHORT / "runs").glob("*-seed*") if (path / "deploy.pt").is_file())


def test_the_paper_dataset_regenerates_the_v2_cohorts_data(tmp_path):
    from training.data import open_dataset
    from training.data.config import paper
    from training.data.identity import CONTENT_KEY
    from training.data.writer import write_dataset

    manifest = write_dataset(paper(), tmp_path / "data", progress=False)
    assert manifest[CONTENT_KEY] == _content_sha256(), (
        "`swarm-data --preset paper --seed 0` no longer regenerates the data of the world-v2 cohort in "
        "results/replication-v2: its runs can no longer be continued or re-evaluated (see COMMANDS.md)")
    assert open_dataset(tmp_path / "data").manifest_sha256 == _content_sha256()


def test_the_committed_v2_stage0_is_the_paper_plateau_schedule(capsys):
    from training.cli_train import main
    from training.config import config_from_dict, preset

    recorded = json.loads((STAGE0 / "stage0_config.json").read_text())
    assert config_from_dict(recorded["config"]) == preset("paper", "stage0")
    assert recorded["dataset_manifest_sha256"] == _content_sha256()
    log = [json.loads(line) for line in (STAGE0 / "stage0_log.jsonl").read_text().splitlines()]
    best = min(range(len(log)), key=lambda i: log[i]["selection_loss"])
    assert main(["describe", str(STAGE0 / "stage0.pt")]) == 0
    out = capsys.readouterr().out
    assert f"kept epoch {best}" in out and f"selection loss {log[best]['selection_loss']:.5f}" in out


def test_every_committed_v2_run_was_trained_on_the_cohorts_data_and_stage0():
    runs = _runs()
    if not runs:
        pytest.skip("no stage-1 run of the v2 cohort is committed")
    stage0_sha = hashlib.sha256((STAGE0 / "stage0.pt").read_bytes()).hexdigest()
    for run in runs:
        config = json.loads((run / "config.json").read_text())
        assert config["dataset_manifest_sha256"] == _content_sha256(), run
        assert config["stage0_sha256"] == stage0_sha, run
        assert run == run_dir(COHORT, config["config"]["method"], config["config"]["seed"]), run


def test_the_committed_v2_evaluation_scores_exactly_the_committed_runs():
    runs = _runs()
    if not runs:
        pytest.skip("no stage-1 run of the v2 cohort is committed")
    results = json.loads((COHORT / "eval" / "results.json").read_text())
    assert results["dataset_manifest_sha256"] == _content_sha256()
    assert results["eval_preset"] == "paper" and not results["protocol_deviations"]
    # A seed whose other method is not finished yet is committed but not evaluated.
    seeds = {int(run.name.rsplit("-seed", 1)[1]) for run in runs}
    paired = [run_dir(COHORT, method, seed) for seed in sorted(seeds) for method in METHODS
              if all(run_dir(COHORT, m, seed) in runs for m in METHODS)]
    committed = {run.name: hashlib.sha256((run / "deploy.pt").read_bytes()).hexdigest() for run in paired}
    assert {name: entry["deploy_sha256"] for name, entry in results["runs"].items()} == committed
    assert len(results["pairs"]) == len(paired) // len(METHODS) >= 1
