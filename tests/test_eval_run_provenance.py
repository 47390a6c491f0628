"""A run folder's ``config.json`` must agree with what its ``deploy.pt`` records about the dataset and
the stage-0 checkpoint it was trained from: a deploy.pt copied in from a run on another dataset or
stage 0 is refused in one line (``swarm-eval`` exits 2), while checkpoints whose meta predates those
keys, and the committed replication runs, still read."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from agents import Agent
from swarm_common.cli import UsageError
from training import cli_data, cli_eval
from training.eval.runs import check_runs, read_run

REPO = Path(__file__).resolve().parents[1]
DATA_SHA, OTHER_DATA_SHA = "d" * 64, "e" * 64
STAGE0_SHA, OTHER_STAGE0_SHA = "5" * 64, "6" * 64


def _run(root: Path, name: str, *, config_json: dict, meta: dict) -> Path:
    """A stand-in run folder: a randomly initialised agent with ``meta`` and a ``config.json``."""
    method, seed = name.rsplit("-seed", 1)
    run = root / name
    run.mkdir(parents=True)
    Agent(seed=int(seed)).export(run / "deploy.pt", {"method": method, "seed": int(seed), **meta})
    (run / "config.json").write_text(json.dumps({"config": {"method": method, "seed": int(seed)}, **config_json}))
    return run


def _refusal(run: Path) -> str:
    record = read_run(run)
    with pytest.raises(UsageError) as info:
        check_runs([record], DATA_SHA, paired=False)
    message = str(info.value)
    assert len(message.splitlines()) == 1 and "refusing a mislabelled run" in message, message
    return message


def test_a_deploy_from_another_dataset_is_refused(tmp_path):
    run = _run(tmp_path, "future-recon-seed0",
               config_json={"dataset_manifest_sha256": DATA_SHA, "stage0_sha256": STAGE0_SHA},
               meta={"dataset_manifest_sha256": OTHER_DATA_SHA, "stage0_sha256": STAGE0_SHA})
    message = _refusal(run)
    assert "dataset" in message and DATA_SHA[:12] in message and OTHER_DATA_SHA[:12] in message


@pytest.mark.parametrize("key", ["stage0_sha256", "stage0_checkpoint_sha256"])
def test_a_deploy_from_another_stage0_is_refused(tmp_path, key):
    run = _run(tmp_path, "cs-jepa-seed1", config_json={"dataset_manifest_sha256": DATA_SHA, key: STAGE0_SHA},
               meta={"dataset_manifest_sha256": DATA_SHA, "stage0_sha256": OTHER_STAGE0_SHA})
    assert "stage-0" in _refusal(run)


def test_a_deploy_whose_meta_predates_the_hashes_still_reads(tmp_path):
    run = _run(tmp_path, "cs-jepa-seed2", config_json={"dataset_manifest_sha256": DATA_SHA,
                                                       "stage0_sha256": STAGE0_SHA}, meta={})
    record = read_run(run)
    assert (record.manifest_sha256, record.stage0_sha256) == (DATA_SHA, STAGE0_SHA)
    check_runs([record], DATA_SHA, paired=False)


def test_the_committed_replication_runs_still_read():
    runs = sorted((REPO / "results" / "replication" / "runs").glob("*-seed*"))
    if not runs:
        pytest.skip("committed replication runs are not in this checkout")
    records = [read_run(run) for run in runs]
    check_runs(records, records[0].manifest_sha256)
    # Their meta records both hashes, so the comparison really ran on them.
    assert all(r.deploy_manifest_sha256 and r.deploy_stage0_sha256 for r in records)


def test_swarm_eval_exits_2_on_a_swapped_in_deploy(tmp_path, capsys):
    from training.data import open_dataset

    data = tmp_path / "data"
    assert cli_data.main(["--preset", "smoke", "--out", str(data), "--no-progress"]) == 0
    sha = open_dataset(data).manifest_sha256
    honest = {"dataset_manifest_sha256": sha, "stage0_sha256": STAGE0_SHA}
    good = _run(tmp_path / "runs", "cs-jepa-seed0", config_json=honest, meta=honest)
    # config.json copied from a run on this dataset; deploy.pt from one on another dataset and stage 0.
    swapped = _run(tmp_path / "runs", "future-recon-seed0", config_json=honest,
                   meta={"dataset_manifest_sha256": OTHER_DATA_SHA, "stage0_sha256": OTHER_STAGE0_SHA})
    capsys.readouterr()
    code = cli_eval.main(["--data", str(data), "--runs", str(good), str(swapped), "--out", str(tmp_path / "ev"),
                          "--preset", "smoke", "--no-progress", "--set", "families=id_test"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "future-recon-seed0" in err and "mislabelled" in err
    assert not (tmp_path / "ev" / "results.json").exists()
