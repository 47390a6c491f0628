"""The physics-server node driven in process through a stand-in Zenoh session whose robots answer
each state at once: deaths, absent robots, kept commands, stop, progress, late commands, the
lockstep barrier and the real-time factor."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest


from swarm_runtime import codec
from swarm_runtime.config import FaultConfig, RunConfig
from swarm_runtime.wire_spec import WireSpec

WIRE = WireSpec.default()


class _Sample:
    def __init__(self, key: str, payload: bytes = b"", kind: str = "SampleKind.PUT"):
        self.key_expr, self.kind, self.payload, self._raw = key, kind, self, payload

    def to_bytes(self) -> bytes:
        return self._raw


class _Handle:
    def undeclare(self) -> None:
        pass


class _Pub:
    def __init__(self, key: str, session: "_Session"):
        self.key, self.session, self.items = key, session, []

    def put(self, payload) -> None:
        self.items.append(payload)
        self.session.on_put(self.key, payload)


class _Session:
    """What ServerNode.run needs of a Zenoh session. ``policy(robot, step)`` -> acc, None (no
    answer) or ("stale", acc) (a command for the previous step); ``delay`` (robot -> s) answers from
    a timer thread; ``events``: (robot, step) -> (who, kind), a liveliness change of robot ``who``
    sent as ``robot``'s state of ``step`` goes out (a robot that dies there does not answer);
    ``late``: robots whose token does not exist yet when the server starts."""

    def __init__(self, cfg: RunConfig, policy, delay=None, events=None, late=()):
        from swarm_runtime.bus import Keys

        self.cfg, self.keys, self.rh = cfg, Keys(cfg.run_id), codec.run_hash(cfg.run_id)
        self.policy, self.delay, self.events = policy, delay or {}, events or {}
        self.tokens = [self.keys.robot_alive(i) for i in range(cfg.robots) if i not in cfg.absent and i not in late]
        self.tokens.append(self.keys.recorder_alive())
        self.subs, self.live_subs, self.pubs, self.timers = [], [], {}, []

    def declare_publisher(self, key, **_):
        return self.pubs.setdefault(key, _Pub(key, self))

    def declare_subscriber(self, key, cb):
        self.subs.append((key, cb))
        return _Handle()

    def liveliness(self):
        return _Liveliness(self)

    def close(self) -> None:
        for t in self.timers:
            t.join()

    @staticmethod
    def _matches(pattern: str, key: str) -> bool:
        return key.startswith(pattern[:-1]) and "/" not in key[len(pattern) - 1:] if pattern.endswith("*") else key == pattern

    def declare_subscriber_live(self, key, cb):
        self.live_subs.append((key, cb))
        for tok in self.tokens:  # history=True: the tokens that exist already
            if self._matches(key, tok):
                cb(_Sample(tok))
        return _Handle()

    def liveliness_change(self, robot: int, kind: str) -> None:
        for key, cb in self.live_subs:
            if self._matches(key, self.keys.robot_alive(robot)):
                cb(_Sample(self.keys.robot_alive(robot), kind=kind))

    def on_put(self, key: str, payload) -> None:
        if "/state/" not in key:
            return
        st = codec.decode_state(payload, self.rh, self.cfg.robots, spec=WIRE)
        change = self.events.get((st.sender, st.step))
        if change:
            self.liveliness_change(*change)
            if change == (st.sender, "SampleKind.DELETE"):
                return
        answer = np.zeros(2) if st.step < 0 else self.policy(st.sender, st.step)
        if answer is None:
            return
        step = st.step
        if isinstance(answer, tuple):
            answer, step = answer[1], st.step - 1
        raw = codec.encode_command(self.rh, st.sender, st.episode, step, np.asarray(answer, np.float32), True)
        send = lambda: [cb(_Sample(self.keys.cmd(st.sender), raw))  # noqa: E731
                        for k, cb in self.subs if k == self.keys.cmd("*")]
        if st.step >= 0 and st.sender in self.delay:
            timer = threading.Timer(self.delay[st.sender], send)
            self.timers.append(timer)
            timer.start()
        else:
            send()


class _Liveliness:
    def __init__(self, session):
        self.session = session

    def declare_subscriber(self, key, cb, history=False):
        return self.session.declare_subscriber_live(key, cb)

    def declare_token(self, key):
        return _Handle()


def _serve(tmp_path, monkeypatch, cfg: RunConfig, policy, **session_kw):
    """Run ServerNode.run against the stand-in session; returns (server.json, record, session)."""
    from physics_server.engine_record import EngineRecord
    from swarm_runtime import server_node

    session = _Session(cfg, policy, **session_kw)
    monkeypatch.setattr(server_node, "open_client", lambda port: session)
    monkeypatch.setattr(server_node, "declare_data_publisher", lambda s, key: s.declare_publisher(key))
    monkeypatch.setattr(server_node, "ignore_stop_signals", lambda: None)  # pytest's own handlers stay
    server_node.ServerNode(cfg, 0, tmp_path).run()
    stats = json.loads((tmp_path / "server.json").read_text())
    return stats, EngineRecord.load(tmp_path / "episodes" / "episode_000.npz"), session


def _cfg(**kw):
    base = dict(robots=5, faults="clean", fault=FaultConfig.preset("clean"), steps=8, graph="ring",
                run_id="server-harness", step_deadline_s=0.3, startup_timeout_s=5.0)
    base.update(kw)
    return RunConfig(**base)


def _acc(robot, step):
    return np.array([0.1 * (robot + 1), 0.01 * step])


def test_server_death_absence_missing_command_stop_and_progress(tmp_path, monkeypatch):
    cfg = _cfg(absent=(4,))
    policy = lambda robot, step: None if (robot, step) == (1, 5) else _acc(robot, step)  # noqa: E731
    stats, rec, session = _serve(tmp_path, monkeypatch, cfg, policy,
                                 events={(2, 3): (2, "SampleKind.DELETE"), (0, 6): (2, "SampleKind.PUT")})
    keys = session.keys
    # a robot that never started is nobody's neighbour, from the pre-episode round on, and
    # inactive in every stepped frame (frame 0 is recorded by engine.reset, before the server
    # deactivates it, so there the absent robot still shows as active)
    for item in session.pubs[keys.state(3)].items[:2]:
        st = codec.decode_state(item, session.rh, cfg.robots, spec=WIRE)
        assert st.step in (-1, 0) and 4 not in st.neighbors and 4 not in st.listen
    assert not rec.active[1:, 4].any()
    assert stats["never_started"] == [4]  # not the robot that died later
    # robot 2 died at step 3: inactive from the frame after it, recorded with where it died
    assert rec.active[:4, 2].all() and not rec.active[4:, 2].any()
    assert stats["deaths"] == {"2": {"episode": 0, "step": 3}}
    # a token that reappears does not bring the dead robot back: no more states for it
    steps_to_2 = [codec.decode_state(p, session.rh, cfg.robots, spec=WIRE).step
                  for p in session.pubs[keys.state(2)].items]
    assert steps_to_2 == [-1, 0, 1, 2, 3]
    # robot 1 said nothing at step 5: its step-4 command is kept and counted missing
    np.testing.assert_allclose(rec.commands[6, 1], _acc(1, 4), rtol=1e-6)
    np.testing.assert_allclose(rec.commands[5, 1], _acc(1, 4), rtol=1e-6)
    np.testing.assert_allclose(rec.commands[7, 1], _acc(1, 6), rtol=1e-6)
    assert stats["missing_commands"] == 1
    assert stats["expected_commands"] == 4 * 3 + 3 * 5  # 4 live robots at steps 0-2, 3 from step 3
    # the run ends with a stop for this run; the last progress message names the last step
    control = [json.loads(m) for m in session.pubs[keys.control()].items]
    assert control[-1] == {"kind": "stop", "run": cfg.run_id}
    progress = [json.loads(m) for m in session.pubs[keys.progress()].items if json.loads(m)["kind"] == "step"]
    assert progress[-1]["step"] == cfg.steps and progress[-1]["episode"] == 0 and progress[-1]["alive"] == 3
    # real-time factor over the stepping loops only
    assert stats["real_time_factor"] == pytest.approx(stats["sim_s"] / stats["stepping_wall_s"], rel=1e-12)
    assert stats["ticks"] == cfg.ticks_per_step * cfg.steps and stats["episodes_done"] == [0]


def test_a_robot_that_comes_up_after_the_start_up_timeout_is_reported_as_a_late_start(tmp_path, monkeypatch):
    # It was silently inactive for the episode before (while it stepped and published predictions).
    cfg = _cfg(startup_timeout_s=0.3, episodes=2)
    stats, rec, _ = _serve(tmp_path, monkeypatch, cfg, _acc, late=(4,), events={(0, 3): (4, "SampleKind.PUT")})
    assert stats["late_starts"] == {"4": {"episode": 0, "step": 3}}
    assert stats["never_started"] == [] and stats["deaths"] == {}
    assert not rec.active[1:, 4].any()  # episode 0: deactivated at its reset
    from physics_server.engine_record import EngineRecord

    second = EngineRecord.load(tmp_path / "episodes" / "episode_001.npz")
    assert second.active[1:, 4].all()  # it joins at the next episode


def test_lockstep_waits_for_every_live_robot_and_counts_late_commands(tmp_path, monkeypatch):
    cfg = _cfg(step_deadline_s=0.5)
    # robot 3 says nothing at step 3, then answers step 4 with its (late) command for step 3
    answers = {(3, 3): None, (3, 4): ("stale", _acc(3, 3))}
    policy = lambda robot, step: answers.get((robot, step), _acc(robot, step))  # noqa: E731
    stats, rec, _ = _serve(tmp_path, monkeypatch, cfg, policy, delay={0: 0.05})  # robot 0 always answers late
    np.testing.assert_allclose(rec.commands[1:, 0], [_acc(0, s) for s in range(cfg.steps)], rtol=1e-6)
    # the step-3 command came late and step 4's is missing: both steps keep the step-2 command
    assert stats["late_commands"] == 1 and stats["missing_commands"] == 2
    np.testing.assert_allclose(rec.commands[4:6, 3], [_acc(3, 2)] * 2, rtol=1e-6)
    assert "replayed" not in stats["rejected"]


def test_a_repeated_command_is_refused_as_a_replay_not_counted_late(tmp_path, monkeypatch):
    # A robot answers each state once: a second command of a step it answered (a replay of genuine
    # traffic) must not count as late, nor be taken as a later step's command.
    cfg = _cfg(step_deadline_s=0.5)
    policy = lambda robot, step: ("stale", _acc(9, 9)) if (robot, step) == (3, 4) else _acc(robot, step)  # noqa: E731
    stats, rec, _ = _serve(tmp_path, monkeypatch, cfg, policy)
    assert stats["late_commands"] == 0 and stats["missing_commands"] == 1
    assert stats["rejected"] == {"replayed": 1}
    np.testing.assert_allclose(rec.commands[5, 3], _acc(3, 3), rtol=1e-6)  # step 3's genuine command kept
