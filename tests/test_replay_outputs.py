"""The replay's outputs on a hand-built record (no processes): the picture reads alone (units,
legends, title), a .gif has one frame per shown model step, an .mcap holds every frame and robot
with messages that match their channels' JSON schemas, and bad flags give one error line."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from PIL import Image

from swarm_runtime.mcap_schemas import CHANNELS
from swarm_runtime.record import load_record
from swarm_runtime.replay import main as replay_main
from swarm_runtime.replay_animation import animation_frames
from test_record_robustness import EPISODES, ROBOTS, STEPS, WIRE, record  # noqa: F401  (record: a fixture)


def _replay(capsys, *argv) -> tuple[int, str, str]:
    code = replay_main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_the_picture_names_its_units_markers_colours_and_curves(record, tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    figures = []
    monkeypatch.setattr(plt, "close", lambda fig: figures.append(fig))
    assert _replay_plot(record, tmp_path)
    fig = figures[0]
    ax_xy, ax_t = fig.axes[:2]
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert (ax_xy.get_xlabel(), ax_xy.get_ylabel()) == ("x (m)", "y (m)")
    assert ax_xy.get_xlim() == (0.0, 10.0)  # the 10 m arena
    markers = [t.get_text() for t in ax_xy.get_legend().get_texts()]
    assert any("start" in m for m in markers) and any("end" in m for m in markers)
    assert any("died" in m for m in markers)
    assert "robot id" in labels  # the colour bar says what the colours mean
    title = ax_xy.get_title()
    assert "robustness-test" in title and "episode 1" in title and "faults clean" in title
    assert ax_t.get_xlabel() == "time (s)"
    curves = [t.get_text() for t in ax_t.get_legend().get_texts()]
    assert len(curves) == 2 and "utility" in curves[0] and "dispersion" in curves[1]
    assert ax_t.get_ylabel().startswith("utility") and any(label.startswith("dispersion") for label in labels)


def _replay_plot(record, tmp_path) -> bool:
    from swarm_runtime.replay import plot_record

    return plot_record(record, tmp_path / "plot.png", episode=1).exists()


@pytest.mark.parametrize("stride", [1, 3])
def test_a_gif_has_one_frame_per_shown_step(record, tmp_path, capsys, stride):
    code, out, _ = _replay(capsys, record, "--out", tmp_path / "run.gif", "--stride", stride, "--fps", 5)
    assert code == 0 and out == f"wrote {tmp_path / 'run.gif'}\n"
    expected = animation_frames(STEPS + 1, stride)
    assert expected == ([0, 1, 2, 3, 4] if stride == 1 else [0, 3, 4])  # the last frame always shows
    with Image.open(tmp_path / "run.gif") as gif:
        assert gif.n_frames == len(expected)
        assert gif.info["duration"] == 200  # 5 frames per second


def test_an_mp4_without_imageio_ffmpeg_says_what_to_install(record, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails as if not installed
    code, _, err = _replay(capsys, record, "--out", tmp_path / "run.mp4")
    assert code == 2 and err.count("\n") == 1 and "pip install imageio-ffmpeg" in err
    assert not (tmp_path / "run.mp4").exists()


@pytest.mark.parametrize("flags, message", [
    (["--stride", "0"], "--stride 0 must be at least 1"),
    (["--fps", "0"], "--fps 0.0 must lie in"),
    (["--fps", "nan"], "--fps nan must lie in"),
    (["--episode", "2"], "episode 2 not in the record"),
])
def test_bad_animation_flags_give_one_line(record, tmp_path, capsys, flags, message):
    code, _, err = _replay(capsys, record, "--out", tmp_path / "run.gif", *flags)
    assert code == 2 and err.startswith("replay: error: ") and err.count("\n") == 1 and message in err, err


def _matches(value, schema: dict, where: str = "message") -> None:
    """``value`` has the types of ``schema`` and no key it does not declare (the subset of JSON
    Schema that mcap_schemas uses)."""
    kinds = schema.get("type")
    kinds = [kinds] if isinstance(kinds, str) else kinds or []
    python = {"object": dict, "array": list, "string": str, "boolean": bool, "integer": int,
              "number": (int, float), "null": type(None)}
    assert any(isinstance(value, python[k]) and not (k in ("integer", "number") and isinstance(value, bool))
               for k in kinds), f"{where}: {value!r} is not {kinds}"
    if isinstance(value, dict) and "properties" in schema:
        extra = set(value) - set(schema["properties"])
        assert not extra, f"{where}: keys {extra} not in the schema"
        for key, item in value.items():
            _matches(item, schema["properties"][key], f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for k, item in enumerate(value):
            _matches(item, schema["items"], f"{where}[{k}]")


def read_mcap(path) -> tuple[dict, dict[str, list], dict[str, str]]:
    """(run metadata, topic -> [(log time, decoded message)], topic -> schema name) of an MCAP file."""
    from mcap.reader import make_reader

    messages: dict[str, list] = {}
    schemas = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json")
            schemas[channel.topic] = schema.name
            messages.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    return metadata["run"], messages, schemas


def test_the_mcap_file_holds_every_frame_and_robot_of_the_record(record, tmp_path, capsys):
    code, out, _ = _replay(capsys, record, "--out", tmp_path / "run.mcap")
    assert code == 0 and out == f"wrote {tmp_path / 'run.mcap'}\n"
    rec = load_record(record)
    run, messages, schemas = read_mcap(tmp_path / "run.mcap")
    assert run["run_id"] == "robustness-test" and run["robots"] == str(ROBOTS)
    assert schemas == {topic: CHANNELS[topic].schema_name for topic in schemas}
    assert "/plans" not in schemas  # the record holds no plans
    frames = EPISODES * (STEPS + 1)
    for topic in ("/robots/positions", "/robots/velocities", "/links", "/swarm", "/scene"):
        assert len(messages[topic]) == frames, topic
    poses = [m for _, m in messages["/robots/positions"]]
    assert {len(m["poses"]) for m in poses} == {ROBOTS}
    positions = np.array([[[p["position"]["x"], p["position"]["y"]] for p in m["poses"]] for m in poses])
    expected = np.concatenate([ep["positions"] for ep in rec.episodes]) * 10.0  # metres
    np.testing.assert_allclose(positions, expected, atol=1e-5)
    # The simulation clock: episode 1 starts one model step after episode 0's last frame.
    times = [t for t, _ in messages["/robots/positions"]]
    assert times == [f * 100_000_000 for f in [*range(STEPS + 1), *range(STEPS + 2, 2 * STEPS + 3)]]
    scene = messages["/scene"][0][1]
    assert sum(e["id"].startswith("robot ") for e in scene["entities"]) == ROBOTS
    # The fixture's predictions: every robot at step 0 of episode 0.
    ((t0, prediction),) = messages["/predictions"]
    assert t0 == 0 and prediction["step"] == 0 and [r["robot"] for r in prediction["robots"]] == list(range(ROBOTS))
    assert "z_hat" not in prediction["robots"][0]
    for topic, items in messages.items():
        for _, message in items:
            _matches(message, CHANNELS[topic].schema, topic)


def test_the_mcap_file_carries_whole_predictions_on_request(record, tmp_path, capsys):
    assert _replay(capsys, record, "--out", tmp_path / "run.mcap", "--z-hat")[0] == 0
    (_, prediction), = read_mcap(tmp_path / "run.mcap")[1]["/predictions"]
    assert prediction["z_shape"] == list(WIRE.z_shape)
    assert len(prediction["robots"][0]["z_hat"]) == WIRE.z_size


def test_every_channel_schema_is_named_json():
    for topic, channel in CHANNELS.items():
        assert topic.startswith("/") and channel.schema["type"] == "object"
        assert json.loads(channel.schema_bytes())["title"] == channel.schema_name
        assert channel.schema_name.startswith(("foxglove.", "csjepa."))
