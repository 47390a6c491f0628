"""The replay of a real `swarm-run` record: its MCAP file reads back with the record's frames,
robots and predictions, and its .mp4 has one video frame per shown model step."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_runtime.record import load_record
from swarm_runtime.replay import main as replay_main
from swarm_runtime.replay_animation import animation_frames
from test_replay_outputs import read_mcap
from test_runtime_support import SwarmRun

ROBOTS, EPISODES, STEPS = 3, 2, 12


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """One finished run for the tests of this file."""
    run = SwarmRun(tmp_path_factory.mktemp("replayed") / "run", "--robots", str(ROBOTS), "--episodes", str(EPISODES),
                   "--steps", str(STEPS), "--faults", "loss", "--graph", "ring")
    try:
        rc, _, err = run.finish()
    finally:
        run.kill_all()
    assert rc == 0, err[-2000:]
    return run.out


def test_the_mcap_file_of_a_real_run_has_the_records_frames_and_robots(run_dir, tmp_path, capsys):
    assert replay_main([str(run_dir), "--out", str(tmp_path / "run.mcap")]) == 0
    capsys.readouterr()
    rec = load_record(run_dir)
    assert len(rec.episodes) == EPISODES
    run, messages, _ = read_mcap(tmp_path / "run.mcap")
    assert run["run_id"] == rec.config.run_id and int(run["robots"]) == rec.config.robots == ROBOTS
    frames = sum(ep["positions"].shape[0] for ep in rec.episodes)
    assert int(run["frames"]) == frames == EPISODES * (STEPS + 1)
    for topic in ("/robots/positions", "/robots/velocities", "/links", "/swarm", "/scene"):
        assert len(messages[topic]) == frames, topic
    poses = [m["poses"] for _, m in messages["/robots/positions"]]
    assert {len(p) for p in poses} == {rec.config.robots}
    xy = np.array([[[q["position"]["x"], q["position"]["y"]] for q in p] for p in poses])
    np.testing.assert_allclose(xy, np.concatenate([ep["positions"] for ep in rec.episodes]) * 10.0, atol=1e-5)
    # One /predictions message per model step with a prediction, one entry per robot that made it.
    predicted = rec.predicted[:EPISODES]  # [E, T, N]
    assert len(messages["/predictions"]) == int(predicted.any(axis=2).sum())
    assert sum(len(m["robots"]) for _, m in messages["/predictions"]) == int(predicted.sum())
    links = [m for _, m in messages["/links"]]
    adjacency = np.concatenate([ep["adjacency"] for ep in rec.episodes])  # [frames, N, N]
    assert [len(m["links"]) for m in links] == [int(np.triu(a, 1).sum()) for a in adjacency]


def test_an_mp4_of_a_real_run_has_one_video_frame_per_shown_step(run_dir, tmp_path, capsys):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")  # the `video` extra
    assert replay_main([str(run_dir), "--out", str(tmp_path / "run.mp4"), "--episode", "1", "--stride", "2"]) == 0
    capsys.readouterr()
    frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(tmp_path / "run.mp4"))
    assert frames == len(animation_frames(STEPS + 1, 2)) == 7
    assert seconds == pytest.approx(frames / 10.0, abs=0.15)  # the default 10 frames per second
