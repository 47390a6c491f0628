"""The counterfactual-branch dataset: config, writer, reader and ``swarm-data branches`` (in process)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from physics_server.branches import PlanFamily, PlanGrid, simulate_branches
from physics_server.observation import build_observation
from training.cli_data import main as swarm_data
from training.data.branch_config import (BRANCH_PRESETS, BranchDataConfig, BranchSplitSpec, branch_episode_seed,
                                         branch_preset, paper, planner, planner_smoke, smoke)
from training.data.branch_reader import BranchDatasetError, open_branch_dataset
from training.data.branch_writer import write_branch_dataset
from training.data.config import ConfigError


@pytest.fixture(scope="module")
def smoke_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("branches") / "smoke"
    write_branch_dataset(smoke(), out)
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_the_paper_preset_plans_the_documented_episodes():
    cfg = paper()
    assert cfg.n_steps == 200 and cfg.world == "v2" and cfg.family.n_plans == 25
    train, test = cfg.plan("train"), cfg.plan("test")
    assert [p.n_robots for p in train] == [8] * 6 + [16] * 6
    assert [p.n_robots for p in test] == [8] * 4 + [16] * 4 + [32] * 4
    assert [p.task for p in train[:4]] == ["flocking", "formation", "coverage", "flocking"]
    assert train[0].context_frames == (15, 51, 87, 123, 159, 195)
    seeds = [p.seed for p in train + test]
    assert len(set(seeds)) == len(seeds) and seeds[0] == branch_episode_seed(0, "train", 0)


def test_the_config_round_trips_and_refuses_unknown_keys():
    cfg = smoke()
    assert BranchDataConfig.from_dict(cfg.to_dict()) == cfg
    assert BranchDataConfig.from_dict(json.loads(json.dumps(cfg.resolved().to_dict()))) == cfg.resolved()
    for bad in ({"sead": 1}, {"train": {"sizes": [6], "episodes": 2, "contexts": 1, "extra": 0}},
                {"family": {"levels": [0.0], "segments": 2}}):
        with pytest.raises(ConfigError) as err:
            BranchDataConfig.from_dict({**cfg.to_dict(), **bad})
        assert "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="contexts"):  # 21 frames fit 40-frame episodes, 30 do not
        dataclasses.replace(smoke(), train=BranchSplitSpec(sizes=(6,), episodes=1, contexts=30)).validate()


def test_the_same_config_writes_the_same_bytes(smoke_dir, tmp_path):
    again = tmp_path / "again"
    manifest = write_branch_dataset(smoke(), again)
    assert _files(again) == _files(smoke_dir)
    assert manifest["format"] == "csjepa-branches" and manifest["config"]["steps"] == 40


def test_the_reader_gives_back_what_the_simulator_made(smoke_dir):
    ds = open_branch_dataset(smoke_dir)
    assert ds.config == smoke().resolved() and ds.sha256 == ds.manifest["content_sha256"]
    episodes = ds.split("test")
    assert [(e.task, e.n_robots) for e in episodes] == [("flocking", 6), ("formation", 8), ("coverage", 10)]
    one = episodes[1]
    base, branches = simulate_branches(ds.config.pointmass(), task=one.task, n_robots=one.n_robots,
                                       graph="small_world", rng=np.random.default_rng(one.seed),
                                       context_frames=[15, 35], family=ds.config.family)
    for f in dataclasses.fields(branches):
        assert np.array_equal(getattr(one.branches, f.name), getattr(branches, f.name)), f.name
    assert np.array_equal(one.episode.positions, base.positions[0])
    assert np.array_equal(one.episode.labels, base.labels[0])
    obs = one.episode.observations()
    assert obs.dtype == np.float32 and obs.shape == (40, 8, 10)
    assert np.array_equal(obs, build_observation(base.positions[0], base.velocities[0], base.task_vectors[0],
                                                 base.active[0]))
    with pytest.raises(BranchDatasetError, match="no split"):
        ds.split("val")


def _copy(src: Path, dst: Path) -> Path:
    for rel, data in _files(src).items():
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        (dst / rel).write_bytes(data)
    return dst


def test_a_corrupt_missing_or_edited_file_is_one_line(smoke_dir, tmp_path):
    bad = _copy(smoke_dir, tmp_path / "bad")
    target = sorted((bad / "train").rglob("branch_utility.npy"))[0]
    data = bytearray(target.read_bytes())
    data[-1] ^= 0xFF  # same size, other bytes: found when the split is read
    target.write_bytes(bytes(data))
    ds = open_branch_dataset(bad)
    with pytest.raises(BranchDatasetError) as err:
        ds.split("train")
    assert "sha256" in str(err.value) and "\n" not in str(err.value)
    target.unlink()
    with pytest.raises(BranchDatasetError, match="missing"):
        open_branch_dataset(bad)
    edited = _copy(smoke_dir, tmp_path / "edited")
    manifest = json.loads((edited / "manifest.json").read_text())
    manifest["config"]["seed"] = 1
    (edited / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BranchDatasetError, match="do not match its config"):
        open_branch_dataset(edited)
    with pytest.raises(BranchDatasetError, match="no manifest.json"):
        open_branch_dataset(tmp_path)


def test_the_command_writes_and_summarises(tmp_path, capsys):
    out = tmp_path / "cli"
    assert swarm_data(["branches", "--preset", "smoke", "--out", str(out), "-q", "--seed", "2"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("wrote 5 episodes with 250 branches to ") and line.endswith(" s")
    assert open_branch_dataset(out).config.seed == 2
    assert swarm_data(["branches", "--preset", "smoke", "--out", str(out), "-q"]) == 2  # exists
    assert "--force" in capsys.readouterr().err
    assert swarm_data(["branches", "--preset", "smoke", "--out", str(out), "-q", "--force",
                       "--set", "graph=ring", "--set", "test.sizes=6,8"]) == 0
    assert open_branch_dataset(out).config.graph == "ring"


@pytest.mark.parametrize("flags, message", [
    (["--set", "nope=1"], "unknown branch config key 'nope'"),
    (["--set", "train.sizes=6,x"], "expected an integer"),
    (["--set", "test.sizes=4,8"], "small_world needs n_robots >= 5"),
    (["--world", "v9"], "unknown world 'v9'"),
    (["--set", "tasks=flocking,herding"], "unknown task 'herding'"),
    (["--set", "graph=grid"], "unknown graph 'grid'"),
    (["--set", "test.contexts=40"], "do not fit"),
    (["--set", "steps=19"], "no context fits"),
    (["--set", "family.levels=0.5,1"], "include 0"),
    (["--preset", "huge"], "invalid choice"),
])
def test_bad_settings_are_one_line_and_write_nothing(tmp_path, capsys, flags, message):
    out = tmp_path / "never"
    assert swarm_data(["branches", "--preset", "smoke", "--out", str(out), "-q", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and err.startswith("swarm-data branches: error:")
    assert list(tmp_path.iterdir()) == []


def test_the_planner_presets_plan_the_documented_episodes():
    cfg = planner()
    assert cfg.family == PlanGrid() and cfg.family.horizon == 8 and cfg.world == "v2" and cfg.n_steps == 200
    train, test = cfg.plan("train"), cfg.plan("test")
    assert [p.n_robots for p in train] == [8] * 12 + [16] * 12 and [len(p.context_frames) for p in train] == [8] * 24
    assert [p.n_robots for p in test] == [8] * 4 + [16] * 4 + [32] * 4 and len(test[0].context_frames) == 6
    assert train[0].context_frames == (15, 40, 65, 90, 116, 141, 166, 191)  # up to 200 - 1 - 8
    assert branch_preset("planner-v1") == dataclasses.replace(cfg, world="v1")
    small = planner_smoke()
    assert small.family == PlanGrid(hold_steps=8) and small.n_steps == 40
    assert (small.train, small.test) == (smoke().train, smoke().test)
    assert {"paper", "paper-v1", "smoke", "planner", "planner-v1", "planner-smoke"} <= set(BRANCH_PRESETS)


@pytest.mark.parametrize("name", sorted(BRANCH_PRESETS))
def test_both_plan_kinds_round_trip_through_the_config(name):
    cfg = branch_preset(name).resolved()
    data = json.loads(json.dumps(cfg.to_dict()))
    assert BranchDataConfig.from_dict(data) == cfg
    if isinstance(cfg.family, PlanFamily):  # written without a kind: sequence manifests keep their bytes
        assert "kind" not in data["family"]
        assert BranchDataConfig.from_dict({**data, "family": {**data["family"], "kind": "sequence"}}) == cfg
    else:
        assert data["family"]["kind"] == "grid"
    for bad in ({"kind": "tree"}, {**data["family"], "hold": 3}):
        with pytest.raises(ConfigError) as err:
            BranchDataConfig.from_dict({**data, "family": bad})
        assert "\n" not in str(err.value) and str(err.value).startswith("family:")


def test_the_planner_smoke_preset_through_the_command(tmp_path, capsys):
    out = tmp_path / "planner"
    assert swarm_data(["branches", "--preset", "planner-smoke", "--out", str(out), "-q"]) == 0
    assert capsys.readouterr().out.startswith("wrote 5 episodes with 250 branches to ")
    ds = open_branch_dataset(out)
    assert ds.config == planner_smoke().resolved()
    assert ds.manifest["fields"]["branches"]["branch_alphas"]["shape"] == ["P", "S", "A"]
    one = ds.split("train")[1]
    assert one.branches.alphas.shape == (25, 8, 2) and one.branches.positions.shape == (2, 25, 8, 8, 2)
    base, branches = simulate_branches(ds.config.pointmass(), task=one.task, n_robots=one.n_robots,
                                       graph="small_world", rng=np.random.default_rng(one.seed),
                                       context_frames=[15, 31], family=PlanGrid())
    for f in dataclasses.fields(branches):
        assert np.array_equal(getattr(one.branches, f.name), getattr(branches, f.name)), f.name
    # A grid's own keys apply; a sequence family's are refused (one line, nothing written).
    assert swarm_data(["branches", "--preset", "planner-smoke", "--out", str(tmp_path / "hold4"), "-q",
                       "--set", "family.hold_steps=4", "--set", "family.cruise_levels=0,1"]) == 0
    capsys.readouterr()
    assert open_branch_dataset(tmp_path / "hold4").config.family == PlanGrid(hold_steps=4, cruise_levels=(0.0, 1.0))
    assert swarm_data(["branches", "--preset", "planner-smoke", "--out", str(tmp_path / "never"), "-q",
                       "--set", "family.levels=0,1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "grid plan family" in err and "\n" not in err and not (tmp_path / "never").exists()


def test_a_manifest_whose_family_was_edited_is_refused_on_read(smoke_dir, tmp_path):
    edited = _copy(smoke_dir, tmp_path / "family")
    manifest = json.loads((edited / "manifest.json").read_text())
    manifest["config"]["family"]["levels"] = [-2.0, -0.5, 0.0, 0.5, 1.0]  # same shapes, other plans
    (edited / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BranchDatasetError) as err:
        open_branch_dataset(edited).split("train")
    assert "branch_alphas" in str(err.value) and "\n" not in str(err.value)
