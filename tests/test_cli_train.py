"""``swarm-train``: argument handling, one-line user errors (exit 2), run layout, describe."""

from __future__ import annotations

import json

import pytest
import torch

from training.cli_train import main
from training.data.config import smoke
from training.data.writer import write_dataset

TINY = ["--set", "max_train_episodes=2", "--set", "max_selection_episodes=2", "--set", "batch_size=32",
        "--set", "epochs=1", "--no-progress"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    write_dataset(smoke(), root / "data", progress=False)
    return root


def _one_line_error(capsys, argv: list[str], needle: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("swarm-train") and needle in err, err


def test_user_errors_are_one_line_with_exit_2(capsys, data_dir, tmp_path):
    data = str(data_dir / "data")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"definitely not torch")
    stage1 = ["stage1", "--preset", "smoke", "--data", data, "--method", "cs-jepa", "--seed", "0", "--out", str(tmp_path / "r")]
    _one_line_error(capsys, [], "required")
    _one_line_error(capsys, ["stage0", "--data", data, "--out", str(tmp_path / "a"), "--bogus"], "unrecognized")
    _one_line_error(capsys, ["stage0", "--data", data, "--out", str(tmp_path / "a"), "--set", "epochz=3"],
                    "unknown stage0 config key: epochz")
    _one_line_error(capsys, ["stage0", "--data", data, "--out", str(tmp_path / "a"), "--set", "epochs=abc"], "epochs")
    _one_line_error(capsys, ["stage0", "--data", data, "--out", str(tmp_path / "a"), "--preset", "huge"], "preset")
    _one_line_error(capsys, ["stage0", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "a")], "nothing")
    _one_line_error(capsys, [*stage1, "--stage0", str(junk)], "cannot read checkpoint")
    _one_line_error(capsys, [*stage1, "--stage0", str(tmp_path / "missing.pt")], "not found")
    _one_line_error(capsys, [*stage1, "--stage0", str(junk), "--set", "seed=4"], "conflicts with the --seed flag")
    with_byol = [("byol" if arg == "cs-jepa" else arg) for arg in stage1]
    _one_line_error(capsys, [*with_byol, "--stage0", str(junk)], "invalid choice")


def test_describe_prints_parameter_counts_for_both_methods(capsys):
    assert main(["describe"]) == 0
    out = capsys.readouterr().out
    assert "deployed" in out and "cs-jepa" in out and "future-recon" in out and "9,607" in out


def test_stage0_then_stage1_write_the_contract_run_layout(capsys, data_dir, tmp_path):
    data = str(data_dir / "data")
    assert main(["stage0", "--preset", "smoke", "--data", data, "--out", str(tmp_path / "s0"), "--seed", "1", *TINY]) == 0
    stage0 = tmp_path / "s0" / "stage0.pt"
    assert torch.load(stage0, weights_only=False)["kind"] == "stage0"
    run = tmp_path / "cs"
    argv = ["stage1", "--preset", "smoke", "--data", data, "--stage0", str(stage0), "--method", "cs-jepa",
            "--seed", "4", "--out", str(run), *TINY]
    assert main(argv) == 0
    for name in ("best.pt", "deploy.pt", "log.jsonl", "config.json", "last.pt"):
        assert (run / name).is_file(), name
    config = json.loads((run / "config.json").read_text())
    assert config["config"]["seed"] == 4 and config["config"]["epochs"] == 1 and config["config"]["method"] == "cs-jepa"
    assert len(config["dataset_manifest_sha256"]) == 64
    best = torch.load(run / "best.pt", weights_only=False)
    assert best["kind"] == "stage1" and best["dataset_manifest_sha256"] == config["dataset_manifest_sha256"]
    assert torch.load(run / "deploy.pt", weights_only=True)["kind"] == "deploy"
    capsys.readouterr()
    assert main(argv) == 0
    assert "already finished" in capsys.readouterr().out
    _one_line_error(capsys, [*argv, "--set", "anchor_weight=1.0"], "different config")
