"""`swarm-run --view --view-save FILE` on a tiny real run: the WebSocket answers on 127.0.0.1 while
the run is on and is gone after it; the live recording has the export's channels with one frame per
model step, whose robots match the run's record; bad view flags are refused in one line."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from swarm_runtime.record import load_record
from test_live_view import FRAME_TOPICS, _port_of, _websocket_handshake
from test_replay_outputs import read_mcap
from test_runtime_support import SwarmRun

ROBOTS, EPISODES, STEPS = 3, 2, 12


def test_a_live_view_serves_on_loopback_and_saves_the_records_frames(tmp_path):
    run = SwarmRun(tmp_path / "run", "--robots", str(ROBOTS), "--episodes", str(EPISODES), "--steps", str(STEPS),
                   "--faults", "clean", "--graph", "ring", "--view", "--view-save", str(tmp_path / "live"))
    try:
        line = run.proc.stderr.readline()  # quiet: the view's line comes first
        port = _port_of(line.strip())
        assert _websocket_handshake(port).startswith(b"HTTP/1.1 101")  # while the run is on
        rc, _, err = run.finish()
    finally:
        run.kill_all()
    assert rc == 0, err[-2000:]
    assert err == "", err  # no warning, and nothing from the SDK about the client that left abruptly
    with pytest.raises(ConnectionRefusedError):  # the server went with the run
        socket.create_connection(("127.0.0.1", port), timeout=5).close()
    rec = load_record(run.out)
    meta, messages, _ = read_mcap(tmp_path / "live.mcap")  # the suffix added
    assert meta["run_id"] == rec.config.run_id and meta["frames"] == str(EPISODES * STEPS)
    assert set(messages) == set(FRAME_TOPICS)
    for topic in FRAME_TOPICS:
        assert len(messages[topic]) == EPISODES * STEPS, topic
    assert [(m["episode"], m["frame"]) for _, m in messages["/swarm"]] == \
        [(e, s) for e in range(EPISODES) for s in range(STEPS)]
    # Frame s of each episode: what the robots stepped from, the record's frame s (frame T has no step).
    positions = np.stack([ep["positions"][:STEPS] for ep in rec.episodes])  # [E, T, N, 2]
    xy = np.array([[[q["position"]["x"], q["position"]["y"]] for q in m["poses"]]
                   for _, m in messages["/robots/positions"]]).reshape(positions.shape)
    np.testing.assert_allclose(xy, positions * 10.0, atol=1e-5)
    utility = np.concatenate([ep["utility"][:STEPS] for ep in rec.episodes])  # [E T]
    np.testing.assert_allclose([m["utility"] for _, m in messages["/swarm"]], utility, atol=1e-4)
    adjacency = np.concatenate([ep["adjacency"][:STEPS] for ep in rec.episodes])  # [E T, N, N]
    assert [len(m["links"]) for _, m in messages["/links"]] == [int(np.triu(a, 1).sum()) for a in adjacency]
    predicted = rec.predicted.reshape(EPISODES * STEPS, ROBOTS)  # [E T, N]
    assert [len(m["robots"]) for _, m in messages["/predictions"]] == predicted.sum(axis=1).tolist()


@pytest.mark.parametrize("flags, message", [
    (["--view-port", "9000"], "--view-port only applies with --view"),
    (["--view", "--view-port", "70000"], "--view-port 70000 is not a TCP port"),
    (["--view-save", "{tmp}"], "is a folder; give a file name such as"),
])
def test_bad_view_flags_are_one_line(tmp_path, capsys, flags, message):
    from swarm_runtime.run_cli import main

    code = main(["--out", str(tmp_path / "run"), *(f.replace("{tmp}", str(tmp_path)) for f in flags)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "run").exists()
