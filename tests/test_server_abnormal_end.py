"""An abnormal end of the physics-server node (a stop signal, the bus gone, a failure) still saves
every frame it stepped and says why it ended in server.json's ``aborted`` (in-process, through the
stand-in session of test_server_node_inprocess)."""

from __future__ import annotations

import json

import pytest

from swarm_runtime.server_node import SAVE_EVERY, abort_reason
from test_server_node_inprocess import _acc, _cfg, _serve


@pytest.mark.parametrize("error, said", [(KeyboardInterrupt, "stopped by a signal at episode 0, step 13"),
                                         (ConnectionError, "lost the bus at episode 0, step 13"),
                                         (RuntimeError, "failed at episode 0, step 13: RuntimeError")])
def test_an_interrupted_server_saves_every_stepped_frame_and_says_why(tmp_path, monkeypatch, error, said):
    from physics_server.engine_record import EngineRecord

    stop_at = SAVE_EVERY + 3  # frames stepped after the last periodic save

    def policy(robot, step):
        if step == stop_at:
            raise error("boom")
        return _acc(robot, step)

    with pytest.raises(error):
        _serve(tmp_path, monkeypatch, _cfg(steps=40), policy)
    stats = json.loads((tmp_path / "server.json").read_text())
    assert said in stats["aborted"]
    frames = EngineRecord.load(tmp_path / "episodes" / "episode_000.npz").positions.shape[0]
    assert frames == stop_at + 1 == stats["ticks"] // _cfg().ticks_per_step + 1  # reset frame + each step


def test_an_abort_before_the_first_episode_names_no_step():
    assert abort_reason(KeyboardInterrupt(), -1, -1) == "the server was stopped by a signal before the first episode"
