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
    episode_file = tmp_path / "episodes" / "episode_000.npz"
    frames = EngineRecord.load(episode_file).positions.shape[0]
    assert frames == stop_at + 1 == stats["ticks"] // _cfg().ticks_per_step + 1  # reset frame + each step
    assert EngineRecord.aborted(episode_file) == stats["aborted"]


def test_an_abort_right_after_a_periodic_save_still_marks_the_episode_file(tmp_path, monkeypatch):
    from physics_server.engine_record import EngineRecord

    def policy(robot, step):
        if step == SAVE_EVERY:  # every stepped frame is already saved
            raise KeyboardInterrupt
        return _acc(robot, step)

    with pytest.raises(KeyboardInterrupt):
        _serve(tmp_path, monkeypatch, _cfg(steps=40), policy)
    said = json.loads((tmp_path / "server.json").read_text())["aborted"]
    assert said and EngineRecord.aborted(tmp_path / "episodes" / "episode_000.npz") == said


def test_an_episode_that_ran_to_its_end_says_so(tmp_path, monkeypatch):
    from physics_server.engine_record import EngineRecord

    _serve(tmp_path, monkeypatch, _cfg(steps=12), _acc)
    assert EngineRecord.aborted(tmp_path / "episodes" / "episode_000.npz") == ""


def test_an_abort_before_the_first_episode_names_no_step():
    assert abort_reason(KeyboardInterrupt(), -1, -1) == "the server was stopped by a signal before the first episode"
