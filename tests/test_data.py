"""Datasets: planning, seeds, byte-identical atomic writes, and the lazy reader."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from physics_server.pointmass import simulate
from training.data import (
    SPLIT_NAMES,
    ConfigError,
    DataConfig,
    DatasetError,
    EpisodeMeta,
    SplitSpec,
    episode_seed,
    open_dataset,
    paper,
    plan_episodes,
    smoke,
)
from training.data import writer
from training.data.writer import DestinationError, resolve_pointmass_config, write_dataset


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def smoke_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("smoke") / "ds"
    write_dataset(smoke(), out, progress=False)
    return out


# --- planning and seeds (no simulation) --------------------------------------------------------

def test_paper_plan_matches_table_ii_stratified_by_task_and_size():
    plan = plan_episodes(paper())
    assert list(plan) == list(SPLIT_NAMES)
    totals = {name: len(eps) for name, eps in plan.items()}
    assert totals == {"train": 120, "model_selection": 30, "id_test": 30, "ring": 30, "mutual_knn": 30,
                      "size_ood": 27}
    tasks = ("flocking", "formation", "coverage")
    expected_graph = {"train": "small_world", "model_selection": "small_world", "id_test": "small_world",
                      "ring": "ring", "mutual_knn": "mutual_knn", "size_ood": "small_world"}
    for name, eps in plan.items():
        assert [m.index for m in eps] == list(range(len(eps)))
        assert {m.graph for m in eps} == {expected_graph[name]}
        strata = Counter((m.task, m.n_robots) for m in eps)
        sizes = (36, 72, 108) if name == "size_ood" else (10, 18)
        per = totals[name] // (3 * len(sizes))
        assert strata == Counter({(t, n): per for t in tasks for n in sizes})
    assert sum(totals.values()) == 267
    # Indices interleave the strata: any prefix of a split is as stratified as its length allows.
    assert len({(m.task, m.n_robots) for m in plan["train"][:6]}) == 6
    assert len({(m.task, m.n_robots) for m in plan["size_ood"][:9]}) == 9
    seeds = [m.seed for eps in plan.values() for m in eps]
    assert len(set(seeds)) == len(seeds)  # every episode of the family is its own draw


def test_seeds_depend_only_on_split_task_size_index():
    base = plan_episodes(paper())
    # Growing a split or dropping a task leaves every other episode's seed unchanged.
    grown = dataclasses.replace(paper(), tasks=("coverage", "flocking"), splits=(
        SplitSpec("train", "small_world", (18, 10), 240),))
    seeds_base = {(m.task, m.n_robots, m.seed) for m in base["train"]}
    seeds_grown = {(m.task, m.n_robots, m.seed) for m in plan_episodes(grown)["train"]}
    assert {s for s in seeds_base if s[0] != "formation"} <= seeds_grown
    first = base["train"][0]
    assert first.seed == episode_seed(0, "train", first.task, first.n_robots, 0)
    assert episode_seed(1, "train", "flocking", 10, 0) != first.seed
    assert episode_seed(0, "id_test", "flocking", 10, 0) != first.seed


@pytest.mark.parametrize("change, fragment", [
    ({"steps": 19}, "steps"),
    ({"seed": -1}, "seed"),
    ({"process_noise": -0.1}, "process_noise"),
    ({"tasks": ()}, "tasks"),
    ({"splits": (SplitSpec("train", "small_world", (10, 18), 7),)}, "stratified"),
    ({"splits": (SplitSpec("bogus", "small_world", (10,), 3),)}, "unknown split"),
    ({"splits": (SplitSpec("train", "small_world", (10, 10), 6),)}, "distinct"),
    ({"pointmass": {"steps": 3}}, "duplicates"),
])
def test_config_validation_is_one_line(change, fragment):
    with pytest.raises(ConfigError, match=fragment) as info:
        dataclasses.replace(DataConfig(), **change).validate()
    assert "\n" not in str(info.value)


def test_config_dict_roundtrip_and_unknown_keys():
    cfg = smoke()
    assert DataConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ConfigError, match="unknown DataConfig key"):
        DataConfig.from_dict({**cfg.to_dict(), "episode_lenght": 3})
    bad_split = {**cfg.to_dict(), "splits": [{"name": "train", "graph": "ring", "sizes": [6], "episodes": 3,
                                               "n": 1}]}
    with pytest.raises(ConfigError, match=r"unknown split key\(s\): n "):
        DataConfig.from_dict(bad_split)


def test_pointmass_overrides_are_checked():
    cfg = dataclasses.replace(smoke(), pointmass={"kick_episode_prob": 0, "layout_weights": [1, 0, 0, 0]})
    pm = resolve_pointmass_config(cfg)
    assert pm.kick_episode_prob == 0.0 and pm.layout_weights == (1, 0, 0, 0) and pm.steps == 40
    with pytest.raises(ConfigError, match=r"unknown PointMassConfig key\(s\): warp "):
        resolve_pointmass_config(dataclasses.replace(smoke(), pointmass={"warp": 1}))
    with pytest.raises(ConfigError, match="wants a number"):
        resolve_pointmass_config(dataclasses.replace(smoke(), pointmass={"dt": "fast"}))
    with pytest.raises(ConfigError, match="invalid PointMassConfig override"):
        resolve_pointmass_config(dataclasses.replace(smoke(), pointmass={"rejoin_prob": 2.0}))


# --- writing -----------------------------------------------------------------------------------

def test_same_seed_gives_byte_identical_files(smoke_dir, tmp_path):
    again = tmp_path / "again"
    write_dataset(smoke(), again, progress=False)
    first, second = _files(smoke_dir), _files(again)
    assert list(first) == list(second)
    assert "manifest.json" in first and "train/flocking-n6/labels.npy" in first
    assert first == second


def test_episodes_do_not_depend_on_what_else_is_generated(smoke_dir, tmp_path):
    full = smoke()
    alone = dataclasses.replace(full, splits=(full.split("size_ood"),))
    write_dataset(alone, tmp_path / "alone", progress=False)
    ours = {k: v for k, v in _files(tmp_path / "alone").items() if k != "manifest.json"}
    theirs = {k: v for k, v in _files(smoke_dir).items() if k.startswith("size_ood/")}
    assert ours == theirs and len(ours) == 2 * 3 * 8


def test_different_seed_gives_different_data(smoke_dir, tmp_path):
    other = tmp_path / "other"
    write_dataset(dataclasses.replace(smoke(), seed=1), other, progress=False)
    a, b = open_dataset(smoke_dir), open_dataset(other)
    assert a.manifest_sha256 != b.manifest_sha256
    ea, eb = a.split("train").load(0), b.split("train").load(0)
    assert ea.meta.seed != eb.meta.seed
    assert not np.array_equal(ea.positions, eb.positions)


def test_manifest_records_config_seeds_and_file_hashes(smoke_dir):
    ds = open_dataset(smoke_dir)
    assert ds.manifest_sha256 == ds.manifest["content_sha256"]  # identity: the data's content hash
    assert DataConfig.from_dict(ds.manifest["config"]) == smoke()
    assert ds.manifest["pointmass_config"]["steps"] == 40
    listed = set(ds.manifest["files"])
    on_disk = {k for k in _files(smoke_dir) if k != "manifest.json"}
    assert listed == on_disk
    for rel, entry in ds.manifest["files"].items():
        assert hashlib.sha256((smoke_dir / rel).read_bytes()).hexdigest() == entry["sha256"]
    assert ds.verify() == len(listed)
    planned = plan_episodes(smoke())
    for name in ds.splits:
        assert ds.split(name).episodes == planned[name]


def test_existing_folder_refused_without_force_and_replaced_with_force(tmp_path):
    cfg = dataclasses.replace(smoke(), splits=(SplitSpec("id_test", "small_world", (6,), 3),))
    out = tmp_path / "ds"
    write_dataset(cfg, out, progress=False)
    old_sha = open_dataset(out).manifest_sha256
    with pytest.raises(DestinationError, match="--force"):
        write_dataset(cfg, out, progress=False)
    write_dataset(dataclasses.replace(cfg, seed=9), out, force=True, progress=False)
    replaced = open_dataset(out)
    assert replaced.manifest_sha256 != old_sha and replaced.manifest["config"]["seed"] == 9
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no temp or old folders left
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("keep me")
    with pytest.raises(DestinationError, match="not a swarm-data dataset"):
        write_dataset(cfg, stranger, force=True, progress=False)
    assert (stranger / "notes.txt").read_text() == "keep me"


@pytest.mark.parametrize("error", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_interrupted_write_leaves_nothing_and_keeps_old_dataset(tmp_path, monkeypatch, error):
    cfg = dataclasses.replace(smoke(), splits=smoke().splits[:2])
    out = tmp_path / "ds"
    write_dataset(cfg, out, progress=False)
    before = _files(out)
    real_write, calls = writer._write_array, []

    def failing_write(path, array):
        calls.append(path)
        if len(calls) == 12:  # mid-way: some groups written, the split unfinished
            raise error
        return real_write(path, array)

    monkeypatch.setattr(writer, "_write_array", failing_write)
    with pytest.raises(type(error)):
        write_dataset(dataclasses.replace(cfg, seed=4), out, force=True, progress=False)
    assert _files(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
    fresh = tmp_path / "fresh"
    calls.clear()
    with pytest.raises(type(error)):
        write_dataset(cfg, fresh, progress=False)
    assert not fresh.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_simulator_contract_violation_is_reported(tmp_path):
    def short_simulate(pm_cfg, **kw):
        batch = simulate(pm_cfg, **kw)
        return dataclasses.replace(batch, labels=batch.labels[..., :9])

    cfg = dataclasses.replace(smoke(), splits=smoke().splits[:1])
    with pytest.raises(RuntimeError, match="labels"):
        write_dataset(cfg, tmp_path / "ds", progress=False, simulate=short_simulate)
    assert list(tmp_path.iterdir()) == []


# --- reading -----------------------------------------------------------------------------------

def test_reader_roundtrip_matches_simulator_for_the_recorded_seed(smoke_dir):
    ds = open_dataset(smoke_dir)
    assert ds.splits == list(SPLIT_NAMES)
    split = ds.split("size_ood")
    assert len(split) == 6
    pm = resolve_pointmass_config(smoke())
    for i in (0, len(split) - 1):
        ep = split.load(i)
        meta = split.episodes[i]
        assert ep.meta == meta and isinstance(meta, EpisodeMeta)
        ref = simulate(pm, task=meta.task, n_robots=meta.n_robots, graph=meta.graph, n_episodes=1,
                       rng=np.random.default_rng(meta.seed))
        for name in ("positions", "velocities", "task_vectors", "active", "adjacency", "targets", "labels",
                     "gains"):
            np.testing.assert_array_equal(getattr(ep, name), getattr(ref, name)[0], err_msg=name)
        obs = ep.observations()  # [T, N, 10]
        assert obs.shape == (40, meta.n_robots, 10) and obs.dtype == np.float32
        np.testing.assert_array_equal(obs, ref.observations()[0])
        assert ep.labels.shape == (40, 10)
        assert not ep.positions.flags.writeable  # a read-only view of the memory map


def test_load_touches_only_its_own_group(smoke_dir, tmp_path):
    copy = tmp_path / "copy"
    for rel, data in _files(smoke_dir).items():
        (copy / rel).parent.mkdir(parents=True, exist_ok=True)
        (copy / rel).write_bytes(data)
    ds = open_dataset(copy)
    split = ds.split("train")
    target = next(m for m in split.episodes if m.task == "coverage" and m.n_robots == 8)
    for path in (copy / "train").iterdir():  # after opening, delete every other group's files
        if path.name != "coverage-n8":
            for f in path.iterdir():
                f.unlink()
    ep = split.load(target.index)
    assert ep.meta == target and ep.positions.shape == (40, 8, 2)
    with pytest.raises(DatasetError, match="cannot memory-map"):
        split.load(0)
    with pytest.raises(IndexError):
        split.load(len(split))
    with pytest.raises(DatasetError, match="no split"):
        ds.split("test")


def test_reader_gives_one_clear_error_on_bad_datasets(smoke_dir, tmp_path):
    with pytest.raises(DatasetError, match="no such dataset"):
        open_dataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="manifest.json"):
        open_dataset(tmp_path / "empty")

    def copy(name: str) -> Path:
        root = tmp_path / name
        for rel, data in _files(smoke_dir).items():
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(data)
        return root

    versioned = copy("versioned")
    manifest = json.loads((versioned / "manifest.json").read_text())
    (versioned / "manifest.json").write_text(json.dumps({**manifest, "format_version": 99}))
    with pytest.raises(DatasetError, match="format version 99"):
        open_dataset(versioned)
    (versioned / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        open_dataset(versioned)

    truncated = copy("truncated")
    labels = truncated / "ring" / "formation-n8" / "labels.npy"
    labels.write_bytes(labels.read_bytes()[:-8])
    with pytest.raises(DatasetError, match="bytes, manifest says"):
        open_dataset(truncated)

    flipped = copy("flipped")
    gains = flipped / "id_test" / "flocking-n6" / "gains.npy"
    data = bytearray(gains.read_bytes())
    data[-1] ^= 0xFF
    gains.write_bytes(bytes(data))
    ds = open_dataset(flipped)  # same size: only verify() can tell
    with pytest.raises(DatasetError, match="sha256 mismatch"):
        ds.verify()
