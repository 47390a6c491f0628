"""A damaged or tampered run record: load_record keeps what is readable (or raises a one-line
ValueError) and replay prints one ``replay: error:`` line with exit 2, never a traceback.

The record is built by hand (no Zenoh, no processes): config.json, two small episodes, a few
predictions and per-robot stats, shaped like what `swarm-run` writes.
"""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest

from physics_server.engine_record import RECORD_FIELDS
from swarm_runtime import codec
from swarm_runtime.config import FaultConfig, RunConfig
from swarm_runtime.record import iter_stream, load_record
from swarm_runtime.replay import main as replay_main
from swarm_runtime.stats import summarize
from swarm_runtime.wire_spec import WireSpec

WIRE = WireSpec.default()

ROBOTS, STEPS, EPISODES = 3, 4, 2


def _episode_arrays(seed: int) -> dict[str, np.ndarray]:
    """The arrays of an EngineRecord for T = STEPS + 1 frames (shapes as in engine_record.py)."""
    rng = np.random.default_rng(seed)
    t, n = STEPS + 1, ROBOTS
    arrays = {
        "positions": rng.uniform(0, 1, (t, n, 2)).astype(np.float32),
        "velocities": np.zeros((t, n, 2), np.float32), "altitude_m": np.ones((t, n), np.float32),
        "commands": np.zeros((t, n, 2), np.float32), "active": np.ones((t, n), bool),
        "adjacency": np.ones((t, n, n), bool), "task_vectors": np.zeros((t, n, 2), np.float32),
        "quantities": np.zeros((t, 10), np.float32), "utility": rng.uniform(0, 1, t).astype(np.float32),
        "targets": np.zeros((n, 2), np.float32),
    }
    assert set(arrays) == set(RECORD_FIELDS)
    return arrays


@pytest.fixture
def record(tmp_path):
    """A small, complete run record folder."""
    run_dir = tmp_path / "run"
    cfg = RunConfig(robots=ROBOTS, faults="clean", fault=FaultConfig.preset("clean"), episodes=EPISODES,
                    steps=STEPS, run_id="robustness-test")
    (run_dir / "episodes").mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    for e in range(EPISODES):
        np.savez(run_dir / "episodes" / f"episode_{e:03d}.npz", **_episode_arrays(e))
    rh = codec.run_hash(cfg.run_id)
    with open(run_dir / "predictions.msgpack", "wb") as fh:
        for sender in range(ROBOTS):
            payload = codec.encode_prediction(rh, sender, 0, 0, np.zeros(WIRE.z_shape, np.float32),
                                              np.zeros(WIRE.obs_width, np.float32), [], [],
                                              np.zeros(WIRE.memory_width, np.float32), spec=WIRE)
            fh.write(msgpack.packb(payload, use_bin_type=True))
    (run_dir / "robots").mkdir()
    for i in range(ROBOTS):
        (run_dir / "robots" / f"{i}.json").write_text(json.dumps({"robot": i, "sent": STEPS}))
    (run_dir / "server.json").write_text(json.dumps({"episodes_done": list(range(EPISODES))}))
    return run_dir


def _replay(capsys, *argv: str) -> tuple[int, str, str]:
    """Run the replay CLI in-process: (exit code, stdout, stderr)."""
    try:
        code = replay_main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2
    assert err.startswith("replay: error: ") and err.count("\n") == 1, err
    for needle in needles:
        assert needle in err, err


def test_good_record_loads_and_replays(record, tmp_path, capsys):
    rec = load_record(record)
    assert len(rec.episodes) == EPISODES and set(rec.episodes[0]) == set(RECORD_FIELDS)
    assert rec.predicted[0, 0].all() and rec.pred_rejected == 0
    assert sorted(rec.robots) == list(range(ROBOTS))
    code, out, _ = _replay(capsys, record, "--out", tmp_path / "plot.png", "--episode", "1")
    assert code == 0 and out.strip() == f"wrote {tmp_path / 'plot.png'}"
    assert (tmp_path / "plot.png").stat().st_size > 0


def test_truncated_episode_ends_the_complete_episodes(record, tmp_path, capsys):
    path = record / "episodes" / "episode_001.npz"
    path.write_bytes(path.read_bytes()[:200])
    rec = load_record(record)
    assert len(rec.episodes) == 1  # episode 0 is complete and kept
    assert "episodes/episode_001.npz" in rec.skipped_files
    code, _, err = _replay(capsys, record, "--out", tmp_path / "plot.png", "--episode", "1")
    _assert_one_line_error(code, err, "episode_001.npz")
    assert _replay(capsys, record, "--out", tmp_path / "plot.png", "--episode", "0")[0] == 0


def test_episode_without_positions_is_not_loadable(record, tmp_path, capsys):
    arrays = _episode_arrays(0)
    del arrays["positions"]
    np.savez(record / "episodes" / "episode_000.npz", **arrays)
    rec = load_record(record)
    assert rec.episodes == [] and "positions" in rec.skipped_files["episodes/episode_000.npz"]
    code, _, err = _replay(capsys, record, "--out", tmp_path / "plot.png")
    _assert_one_line_error(code, err, "episode_000.npz", "positions")


@pytest.mark.parametrize("text, needle", [
    (None, "robots='8' is not an integer"),  # None: config.json with "robots": "8"
    ('{"robots": 8,', "not valid JSON"),
    ("[1, 2]", "not a JSON object"),
])
def test_invalid_config_is_a_one_line_value_error(record, tmp_path, capsys, text, needle):
    path = record / "config.json"
    if text is None:
        text = json.dumps(dict(json.loads(path.read_text()), robots="8"))
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        load_record(record)
    message = str(info.value)
    assert "config.json" in message and needle in message and "\n" not in message
    assert "no config.json" not in message  # the file is there, just invalid
    code, _, err = _replay(capsys, record, "--out", tmp_path / "plot.png")
    _assert_one_line_error(code, err, needle)


@pytest.mark.parametrize("text", ["[1, 2]", '{"sent": 3}', '{"robot": "x"}', '{"robot": 1.5}',
                                  '{"robot": 99}', "{not json"])
def test_unreadable_robot_stats_are_skipped_and_counted(record, text):
    (record / "robots" / "1.json").write_text(text)
    rec = load_record(record)
    assert sorted(rec.robots) == [0, 2]
    assert list(rec.skipped_files) == ["robots/1.json"]
    assert summarize(rec)["robots_without_stats"] == [1]  # swarm-run's summary still works


def test_oversized_stream_object_is_a_corrupt_tail(record):
    stream = record / "predictions.msgpack"
    complete = list(iter_stream(stream))
    with open(stream, "ab") as fh:
        # A bin32 header for 65 MB, then (sparse) zeros: one object larger than the 64 MB buffer.
        size = 65 * 1024 * 1024
        fh.write(b"\xc6" + size.to_bytes(4, "big"))
        fh.truncate(fh.tell() + size)
    assert list(iter_stream(stream)) == complete
    assert load_record(record).predicted[0, 0].all()  # what was read before the tail is kept


def test_out_without_extension_reports_the_file_written(record, tmp_path, capsys):
    code, out, _ = _replay(capsys, record, "--out", tmp_path / "plot")
    assert code == 0 and out.strip() == f"wrote {tmp_path / 'plot.png'}"
    assert (tmp_path / "plot.png").is_file() and not (tmp_path / "plot").exists()


def test_out_that_is_a_directory_is_an_error(record, tmp_path, capsys):
    code, _, err = _replay(capsys, record, "--out", tmp_path)
    _assert_one_line_error(code, err, "is a directory")
    assert not (tmp_path.parent / f"{tmp_path.name}.png").exists()


def _episodes_folder_is_a_file(run_dir):
    for path in (run_dir / "episodes").iterdir():
        path.unlink()
    (run_dir / "episodes").rmdir()
    (run_dir / "episodes").write_text("not a folder")


def _positions_wrong_shape(run_dir):
    arrays = _episode_arrays(0)
    arrays["positions"] = arrays["positions"][:, :, 0]  # [T, N] instead of [T, N, 2]
    np.savez(run_dir / "episodes" / "episode_000.npz", **arrays)


def _utility_wrong_length(run_dir):
    arrays = _episode_arrays(0)
    arrays["utility"] = arrays["utility"][:2]
    np.savez(run_dir / "episodes" / "episode_000.npz", **arrays)


def _episode_is_a_bare_npy(run_dir):
    with open(run_dir / "episodes" / "episode_000.npz", "wb") as fh:
        np.save(fh, np.zeros(3))


def _episode_is_a_directory(run_dir):
    path = run_dir / "episodes" / "episode_000.npz"
    path.unlink()
    path.mkdir()


@pytest.mark.parametrize("tamper, skipped", [
    (_episodes_folder_is_a_file, "episodes"),
    (_positions_wrong_shape, "episodes/episode_000.npz"),
    (_utility_wrong_length, "episodes/episode_000.npz"),
    (_episode_is_a_bare_npy, "episodes/episode_000.npz"),
    (_episode_is_a_directory, "episodes/episode_000.npz"),
])
def test_unloadable_episode_is_skipped_and_replay_says_why(record, tmp_path, capsys, tamper, skipped):
    tamper(record)
    rec = load_record(record)
    assert rec.episodes == [] and skipped in rec.skipped_files
    code, _, err = _replay(capsys, record, "--out", tmp_path / "plot.png")
    _assert_one_line_error(code, err, skipped)


def test_stream_that_is_a_directory_is_skipped(record):
    (record / "predictions.msgpack").unlink()
    (record / "predictions.msgpack").mkdir()
    rec = load_record(record)
    assert not rec.predicted.any() and rec.skipped_files == {"predictions.msgpack": "not a file"}
    assert len(rec.episodes) == EPISODES


def test_summary_sums_every_robots_message_counters(record):
    from swarm_runtime.stats import memory_wire_bytes

    names = ("received", "delivered", "dropped", "late", "used", "ignored")
    for i in range(ROBOTS):  # robot i: distinct counts per robot and per counter, two links
        links = {str(j): {name: 10 * i + k + j for k, name in enumerate(names)} for j in (1, 2)}
        (record / "robots" / f"{i}.json").write_text(json.dumps(
            {"robot": i, "sent": 7 + i, "model_steps": 9 + i, "links": links}))
    summary = summarize(load_record(record))
    messages = summary["messages"]
    assert messages["sent"] == sum(7 + i for i in range(ROBOTS))
    assert summary["predictions"]["published"] == sum(9 + i for i in range(ROBOTS))
    for k, name in enumerate(names):
        assert messages[name] == sum(10 * i + k + j for i in range(ROBOTS) for j in (1, 2)), name
    assert summary["payload_bytes_per_edge_per_step"] == pytest.approx(
        memory_wire_bytes(WIRE) * messages["sent"] / summary["predictions"]["published"])
