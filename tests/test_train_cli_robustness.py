"""``swarm-train`` robustness: edited datasets, bad values, divergence, stage-0 / dataset pairing,
``--threads`` bounds. Every bad input is one line on stderr and a non-zero exit, never a traceback."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from training.checkpointing import write_log
from training.cli_train import main
from training.data.config import smoke
from training.data.writer import write_dataset

TINY = ["--preset", "smoke", "--set", "max_train_episodes=2", "--set", "max_selection_episodes=2",
        "--set", "batch_size=32", "--set", "epochs=1", "--no-progress"]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """A smoke dataset, a train-only dataset and a stage-0 checkpoint trained on the first."""
    root = tmp_path_factory.mktemp("robust")
    write_dataset(smoke(), root / "data", progress=False)
    cfg = smoke()
    write_dataset(type(cfg).from_dict({**cfg.to_dict(), "splits": [cfg.to_dict()["splits"][0]]}),
                  root / "train_only", progress=False)
    assert main(["stage0", "--data", str(root / "data"), "--out", str(root / "s0"), *TINY]) == 0
    return root


def _error(capsys, argv: list[str], needle: str, code: int = 2) -> str:
    assert main(argv) == code
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("swarm-train") and needle in err, err
    return err


def _stage1(env, out, *extra: str, data: str | None = None, stage0: str | None = None) -> list[str]:
    return ["stage1", "--data", data or str(env / "data"), "--stage0", stage0 or str(env / "s0" / "stage0.pt"),
            "--method", "cs-jepa", "--seed", "0", "--out", str(out), *TINY, *extra]


def test_edited_dataset_file_or_manifest_is_refused(capsys, env, tmp_path):
    edited = tmp_path / "npy"
    shutil.copytree(env / "data", edited)
    positions = edited / "train" / "flocking-n6" / "positions.npy"
    array = np.load(positions, mmap_mode="r+")
    array[0, 0, 0, 0] += 0.001  # one value, same size and header
    array.flush()
    del array
    _error(capsys, ["stage0", "--data", str(edited), "--out", str(tmp_path / "a"), *TINY], "positions.npy")
    assert not (tmp_path / "a").exists()

    edited = tmp_path / "manifest"
    shutil.copytree(env / "data", edited)
    manifest = json.loads((edited / "manifest.json").read_text())
    manifest["config"]["seed"] = 7  # the files' hashes still match, the episode seeds do not
    (edited / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    _error(capsys, _stage1(env, tmp_path / "b", data=str(edited)), "manifest.json")


def test_bad_values_files_and_folders_are_one_line_exit_2(capsys, env, tmp_path):
    data, out = str(env / "data"), str(tmp_path / "run")
    stage0 = ["stage0", "--data", data, "--out", out, *TINY]
    _error(capsys, [*stage0, "--seed", "-5"], "seed")
    _error(capsys, [*stage0, "--set", "seed=-1"], "seed")
    _error(capsys, [*stage0, "--set", "seed=99999999999999999999999"], "seed")
    _error(capsys, [*stage0, "--set", "lr=nan"], "lr")
    _error(capsys, [*stage0, "--set", "lr=inf"], "lr")
    _error(capsys, [*stage0, "--set", "grad_clip=nan"], "grad_clip")
    _error(capsys, [*stage0, "--set", "context=100"], "windows")
    _error(capsys, _stage1(env, out)[:-len(TINY)] + ["--seed", "-1", *TINY], "seed")
    _error(capsys, _stage1(env, out, "--set", "weight_decay_start=nan"), "weight_decay_start")
    _error(capsys, _stage1(env, out, "--set", "context=100"), "windows")
    _error(capsys, ["stage0", "--data", str(env / "train_only"), "--out", out, *TINY], "model_selection")
    assert not (tmp_path / "run").exists()  # refused before anything was written

    a_file = tmp_path / "file"
    a_file.write_text("keep me")
    _error(capsys, ["stage0", "--data", data, "--out", str(a_file), *TINY], "run folder")
    _error(capsys, ["stage0", "--data", data, "--out", str(a_file / "sub"), *TINY], "run folder")
    assert a_file.read_text() == "keep me"

    broken = tmp_path / "header"
    shutil.copytree(env / "data", broken)
    target = broken / "train" / "flocking-n6" / "velocities.npy"
    raw = bytearray(target.read_bytes())
    raw[8:20] = b"{'descr': 'X"  # same size, unreadable .npy header
    target.write_bytes(bytes(raw))
    _error(capsys, ["stage0", "--data", str(broken), "--out", out, *TINY], "velocities.npy")

    good = torch.load(env / "s0" / "stage0.pt", weights_only=False)
    for name, change in (("empty", lambda t: torch.empty(0)), ("shape", lambda t: torch.zeros(*t.shape, 2))):
        bad = dict(good, state={part: {k: change(v) for k, v in enc.items()} for part, enc in good["state"].items()})
        torch.save(bad, tmp_path / f"{name}.pt")
        _error(capsys, _stage1(env, out, stage0=str(tmp_path / f"{name}.pt")), "do not match")


def _strict_json(line: str):
    return json.loads(line, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))


def test_diverged_run_stops_with_one_line_and_valid_log(capsys, env, tmp_path):
    run = tmp_path / "s1"
    argv = _stage1(env, run, "--set", "lr=1e6")
    first = _error(capsys, argv, "training diverged at epoch 0 (non-finite loss", code=1)
    assert _error(capsys, argv, "training diverged at epoch", code=1) == first  # not "best.pt not found"
    for line in (run / "log.jsonl").read_text().splitlines():
        _strict_json(line)
    _error(capsys, ["stage0", "--data", str(env / "data"), "--out", str(tmp_path / "s0"), *TINY, "--set", "lr=1e6"],
           "training diverged at epoch 0", code=1)
    assert not (tmp_path / "s0" / "stage0.pt").exists()
    write_log(tmp_path / "log.jsonl", [{"epoch": 0, "online_effective_rank": float("nan")}])
    assert _strict_json((tmp_path / "log.jsonl").read_text())["online_effective_rank"] is None


def test_stage0_checkpoint_of_another_dataset_is_refused(capsys, env, tmp_path):
    other = torch.load(env / "s0" / "stage0.pt", weights_only=False)
    other["dataset_manifest_sha256"] = "0" * 64
    torch.save(other, tmp_path / "other.pt")
    _error(capsys, _stage1(env, tmp_path / "run", stage0=str(tmp_path / "other.pt")), "trained on dataset")
    assert not (tmp_path / "run").exists()


def test_threads_are_bounded(env, tmp_path):
    # A subprocess: the unbounded value segfaults (100000) or hangs (5000) torch.
    for threads in ("100000", "5000"):
        done = subprocess.run([sys.executable, "-m", "training.cli_train", "stage0", "--data", str(env / "data"),
                               "--out", str(tmp_path / "run"), *TINY, "--threads", threads],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 2, done.stderr[-500:]
        assert len(done.stderr.strip().splitlines()) == 1 and "--threads" in done.stderr, done.stderr


def test_a_folder_of_another_run_or_of_nobody_is_never_overwritten(capsys, env, tmp_path):
    # Without last.pt a stage-1 run used to start afresh and replace config.json, best.pt, log.jsonl
    # (and a finished run's deploy.pt) of whatever the folder held.
    foreign = tmp_path / "unrelated"
    foreign.mkdir()
    (foreign / "config.json").write_text('{"my": "precious settings"}')
    (foreign / "best.pt").write_text("keep")
    before = {p.name: p.read_bytes() for p in foreign.iterdir()}
    _error(capsys, _stage1(env, foreign), "already holds config.json, best.pt of another run")
    assert {p.name: p.read_bytes() for p in foreign.iterdir()} == before

    finished = tmp_path / "finished"
    assert main(_stage1(env, finished)) == 0
    capsys.readouterr()
    (finished / "last.pt").unlink()
    before = {p.name: p.read_bytes() for p in finished.iterdir()}
    other = _stage1(env, finished)
    other[other.index("--seed") + 1] = "5"
    _error(capsys, other, "of another run and no last.pt")
    assert {p.name: p.read_bytes() for p in finished.iterdir()} == before
    # the same command again: its own config.json, so it may start over (killed before epoch 0 ended)
    assert main(_stage1(env, finished)) == 0

    s0 = tmp_path / "s0_foreign"
    s0.mkdir()
    (s0 / "stage0.pt").write_text("someone's")
    _error(capsys, ["stage0", "--data", str(env / "data"), "--out", str(s0), *TINY], "already holds stage0.pt")
    assert (s0 / "stage0.pt").read_text() == "someone's"


@pytest.mark.parametrize("name", ["deploy.pt", "best.pt", "config.json", "log.jsonl", "last.pt"])
def test_a_folder_where_a_run_file_goes_is_refused_before_any_work(capsys, env, tmp_path, name):
    # It trained every epoch, then died with IsADirectoryError (and a rerun said "already finished").
    out = tmp_path / "run"
    (out / name).mkdir(parents=True)
    _error(capsys, _stage1(env, out), f"{out / name} is not a file")
    assert sorted(p.name for p in out.iterdir()) == [name]
