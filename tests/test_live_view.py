"""The live view (swarm_runtime/live_view.py) fed a hand-made prediction stream, in this process:
its MCAP file has one frame per model step on the export's channels, with the robots' states from
their observations; its WebSocket server answers on 127.0.0.1 and is gone once closed; a missing SDK
or a busy port is one warning line."""

from __future__ import annotations

import base64
import os
import socket
import sys

import numpy as np
import pytest

from physics_server.collective import collective_state, utility
from physics_server.observation import build_observation
from swarm_runtime import codec
from swarm_runtime.config import RunConfig
from swarm_runtime.live_view import ViewOptions, start_view
from swarm_runtime.mcap_schemas import CHANNELS
from test_replay_outputs import _matches, read_mcap

ROBOTS, EPISODES, STEPS = 3, 2, 4
FRAME_TOPICS = ("/robots/positions", "/robots/velocities", "/links", "/swarm", "/scene", "/predictions")


def _config() -> RunConfig:
    return RunConfig(robots=ROBOTS, episodes=EPISODES, steps=STEPS, faults="clean", run_id="live-view-test")


def _states(rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """positions, velocities [E, T, N, 2], active [E, T, N]: robot 1 dies at step 3 of episode 1."""
    pos = rng.uniform(0.2, 0.8, (EPISODES, STEPS, ROBOTS, 2)).astype(np.float32)
    vel = rng.uniform(-0.5, 0.5, (EPISODES, STEPS, ROBOTS, 2)).astype(np.float32)
    active = np.ones((EPISODES, STEPS, ROBOTS), bool)
    active[1, 3, 1] = False
    return pos, vel, active


def _stream(cfg: RunConfig, pos, vel, active):
    """(key robot, payload) in arrival order: robot 2 skips step 1 of episode 0; its step 2 comes
    after robot 0's step 3 (late, but still in time); a replay and a forged key are mixed in."""
    rh = codec.run_hash(cfg.run_id)
    wire = cfg.wire
    task = np.tile(np.float32([1.0, 0.0]), (ROBOTS, 1))
    late = None
    for e in range(EPISODES):
        obs = build_observation(pos[e], vel[e], np.broadcast_to(task, pos[e].shape), active[e])  # [T, N, 10]
        for s in range(STEPS):
            for i in range(ROBOTS):
                if (e, s, i) == (0, 1, 2):
                    continue
                payload = codec.encode_prediction(rh, i, e, s, np.full(wire.z_shape, i + s, np.float32), obs[s, i],
                                                  [k for k in range(ROBOTS) if k != i], [(i + 1) % ROBOTS],
                                                  np.zeros(wire.memory_width, np.float32), spec=wire)
                if (e, s, i) == (0, 2, 2):
                    late = payload
                    continue
                yield i, payload
                if (e, s, i) == (0, 3, 0):
                    yield 2, late
                if (e, s, i) == (0, 0, 1):
                    yield 1, payload  # a replay: the first one stays
                    yield 0, payload  # under another robot's key: refused


def test_the_live_recording_has_a_frame_per_step_with_the_robots_states(tmp_path):
    cfg = _config()
    pos, vel, active = _states(np.random.default_rng(0))
    lines = []
    view = start_view(cfg, ViewOptions(save=tmp_path / "live.mcap"), lines.append)
    for key_robot, payload in _stream(cfg, pos, vel, active):
        view.take_prediction(key_robot, payload)
    view.close()
    assert lines == []
    run, messages, schemas = read_mcap(tmp_path / "live.mcap")
    assert run["run_id"] == cfg.run_id and run["frames"] == str(EPISODES * STEPS) and run["episodes_saved"] == "2"
    assert schemas == {topic: CHANNELS[topic].schema_name for topic in FRAME_TOPICS}
    for topic in FRAME_TOPICS:
        assert len(messages[topic]) == EPISODES * STEPS, topic
        for _, message in messages[topic]:
            _matches(message, CHANNELS[topic].schema, topic)
    frames = [(m["episode"], m["frame"]) for _, m in messages["/swarm"]]
    assert frames == [(e, s) for e in range(EPISODES) for s in range(STEPS)]
    # Log times: frame f of episode e at (e (T + 2) + f) model steps, as in the export.
    assert [t for t, _ in messages["/swarm"]] == [(e * (STEPS + 2) + s) * 100_000_000 for e, s in frames]
    xy = np.array([[[q["position"]["x"], q["position"]["y"]] for q in m["poses"]]
                   for _, m in messages["/robots/positions"]]).reshape(EPISODES, STEPS, ROBOTS, 2)
    expected = pos.copy()
    expected[0, 1, 2] = pos[0, 0, 2]  # skipped: its last state
    expected[1, 3, 1] = pos[1, 2, 1]  # inactive: where it was
    np.testing.assert_allclose(xy, expected * 10.0, atol=1e-5)
    swarm = [m for _, m in messages["/swarm"]]
    assert [m["alive"] for m in swarm] == [3] * 7 + [2]
    q = collective_state(pos[0, 0], vel[0, 0], active[0, 0], np.tile(np.float32([1.0, 0.0]), (ROBOTS, 1)),
                         cfg.task)
    assert swarm[0]["utility"] == pytest.approx(float(utility(q)), abs=1e-6)
    predictions = [m for _, m in messages["/predictions"]]
    assert [len(m["robots"]) for m in predictions] == [3, 2, 3, 3] + [3] * 4
    assert predictions[0]["robots"][1]["neighbours"] == [0, 2] and predictions[0]["robots"][1]["used"] == [2]
    assert [len(m["links"]) for _, m in messages["/links"]] == [3] * 7 + [1]  # the dead robot's links go


def _websocket_handshake(port: int) -> bytes:
    """The server's answer to a Foxglove WebSocket upgrade request."""
    key = base64.b64encode(os.urandom(16)).decode()
    with socket.create_connection(("127.0.0.1", port), timeout=5) as conn:
        conn.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                      f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                      "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n").encode())
        return conn.recv(4096)


def _port_of(line: str) -> int:
    assert line.startswith("swarm-run: live view on ws://127.0.0.1:"), line
    return int(line.split("ws://127.0.0.1:")[1].split()[0])


def test_the_server_answers_on_loopback_and_is_gone_once_closed(tmp_path):
    lines = []
    view = start_view(_config(), ViewOptions(serve=True), lines.append)
    assert len(lines) == 1
    port = _port_of(lines[0])
    assert _websocket_handshake(port).startswith(b"HTTP/1.1 101")
    view.close()
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=5).close()


def test_a_busy_port_is_one_warning_and_the_recording_goes_on(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        lines = []
        view = start_view(_config(), ViewOptions(serve=True, port=port, save=tmp_path / "live.mcap"), lines.append)
        assert len(lines) == 1 and lines[0].startswith(f"swarm-run: warning: no live view on 127.0.0.1:{port}: ")
        assert "in use" in lines[0]
        view.close()
    assert read_mcap(tmp_path / "live.mcap")[0]["frames"] == "0"


def test_without_the_sdk_the_view_is_one_warning(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "foxglove", None)  # import fails as if not installed
    lines = []
    assert start_view(_config(), ViewOptions(serve=True, save=tmp_path / "live.mcap"), lines.append) is None
    assert lines == ["swarm-run: warning: no live view: the Foxglove SDK is not installed (pip install foxglove-sdk)"]
    assert not (tmp_path / "live.mcap").exists()


def test_no_view_asked_starts_nothing():
    assert start_view(_config(), ViewOptions(), print) is None
    with pytest.raises(ValueError, match="--view-port 70000 is not a TCP port"):
        ViewOptions(serve=True, port=70000)


def test_a_view_that_fails_mid_run_is_one_warning_and_takes_nothing_more(tmp_path, monkeypatch):
    import swarm_runtime.foxglove_messages as messages

    cfg = _config()
    lines = []
    view = start_view(cfg, ViewOptions(save=tmp_path / "live.mcap"), lines.append)
    monkeypatch.setattr(messages, "frame_messages", lambda *a, **k: iter([("/swarm", {"utility": float("nan")})]))
    for key_robot, payload in _stream(cfg, *_states(np.random.default_rng(1))):
        view.take_prediction(key_robot, payload)
    view.close()
    assert len(lines) == 1 and lines[0].startswith("swarm-run: warning: the live view stopped: "), lines
    assert view.inbox.empty()
    assert read_mcap(tmp_path / "live.mcap")[0]["frames"] == "0"
