"""Stored episodes are each their own seeded draw, row by row, and --force never replaces a
folder that is not a swarm-data dataset."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from training.data import open_dataset, smoke
from training.data.writer import DestinationError, resolve_pointmass_config, write_dataset

def test_every_episode_of_a_multi_episode_group_is_its_own_seeded_draw(smoke_data_dir):
    """Catches a group simulated from one shared Generator, or the wrong row of a group file: every
    row of every two-episode train group equals its own seeded simulation."""
    from physics_server.pointmass import simulate

    split = open_dataset(smoke_data_dir).split("train")  # smoke: 2 episodes per (task, N) group
    pm = resolve_pointmass_config(smoke())
    by_group: dict[tuple[str, int], list[int]] = {}
    for m in split.episodes:
        by_group.setdefault((m.task, m.n_robots), []).append(m.index)
    assert all(len(v) == 2 for v in by_group.values())
    for indices in by_group.values():
        for i in indices:  # row 0 and row 1 of the group's files
            ep, meta = split.load(i), split.episodes[i]
            ref = simulate(pm, task=meta.task, n_robots=meta.n_robots, graph=meta.graph, n_episodes=1,
                           rng=np.random.default_rng(meta.seed))
            for name in ("positions", "labels", "gains", "active"):
                np.testing.assert_array_equal(getattr(ep, name), getattr(ref, name)[0], err_msg=f"{i} {name}")


def test_force_refuses_a_folder_whose_manifest_is_not_a_swarm_data_manifest(tmp_path):
    """--force must not replace a non-empty folder just because it holds *a* manifest.json."""
    cfg = dataclasses.replace(smoke(), splits=(smoke().split("id_test"),))
    other = tmp_path / "other"
    other.mkdir()
    (other / "manifest.json").write_text(json.dumps({"format": "some-other-tool", "files": {}}))
    (other / "results.csv").write_text("keep me")
    with pytest.raises(DestinationError, match="not a swarm-data dataset"):
        write_dataset(cfg, other, force=True, progress=False)
    assert (other / "results.csv").read_text() == "keep me"

