"""Bus authentication and access control: a run's router (``python -m swarm_runtime.bus --router``
with the settings ``bus_auth.write_run_credentials`` writes) refuses clients without valid
credentials, and a role's messages outside its own keys never reach a subscriber."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import time

import pytest

from swarm_runtime import bus_auth
from swarm_runtime.bus import Keys, client_config, closing, free_port, open_client, port_open, router_config
from swarm_runtime.bus_auth import RECORDER, SERVER, Credentials, robot_role, run_credentials

RUN_ID = "access-test"
ROBOTS = [0, 1, 2, 3]
KEYS = Keys(RUN_ID)
SETTLE_S = 0.5  # loopback delivery takes milliseconds; a refused message never comes


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    """(port, run folder) of a router with fresh credentials for robots 0..3."""
    run_dir = tmp_path_factory.mktemp("run")
    bus_auth.write_run_credentials(run_dir, RUN_ID, ROBOTS)
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "swarm_runtime.bus", "--router", str(port),
                             str(bus_auth.router_file(run_dir))], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 20.0
        while not port_open(port):
            assert proc.poll() is None and time.monotonic() < deadline, "the router did not start"
            time.sleep(0.05)
        yield port, run_dir
    finally:
        proc.terminate()
        proc.wait(10)


class Listener:
    """Samples (key, payload) and liveliness events a client collects."""

    def __init__(self):
        self.samples: list[tuple[str, bytes]] = []
        self.tokens: list[str] = []

    def sample(self, s) -> None:
        self.samples.append((str(s.key_expr), s.payload.to_bytes()))

    def token(self, s) -> None:
        self.tokens.append(str(s.key_expr))


def test_credential_files_are_private_fresh_and_never_shown(tmp_path):
    bus_auth.write_run_credentials(tmp_path, RUN_ID, ROBOTS)
    folder = bus_auth.auth_folder(tmp_path)
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    files = sorted(folder.iterdir())
    assert files and all(stat.S_IMODE(f.stat().st_mode) == 0o600 for f in files)
    roles = [SERVER, RECORDER, *map(robot_role, ROBOTS)]
    creds = {role: run_credentials(tmp_path, role) for role in roles}
    assert [c.user for c in creds.values()] == roles
    assert len({c.password for c in creds.values()}) == len(roles)  # one password per role
    assert all(c.password not in repr(c) for c in creds.values())
    assert all(c.password not in bus_auth.router_file(tmp_path).read_text() for c in creds.values())
    with pytest.raises(FileExistsError):  # credentials are never reused or overwritten
        bus_auth.write_run_credentials(tmp_path, RUN_ID, ROBOTS)
    other = tmp_path / "other"
    other.mkdir()
    bus_auth.write_run_credentials(other, RUN_ID, ROBOTS)
    assert run_credentials(other, SERVER).password != creds[SERVER].password
    bus_auth.remove_run_credentials(tmp_path)
    assert not folder.exists()


def test_configs_with_credentials_stay_on_loopback_without_scouting(tmp_path):
    bus_auth.write_run_credentials(tmp_path, RUN_ID, ROBOTS)
    router = router_config(7447, bus_auth.read_router_settings(bus_auth.router_file(tmp_path)))
    client = client_config(7447, run_credentials(tmp_path, SERVER))
    for cfg, listen, connect in ((router, ["tcp/127.0.0.1:7447"], []), (client, [], ["tcp/127.0.0.1:7447"])):
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
        assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
        assert json.loads(cfg.get_json("listen/endpoints")) == listen
        assert json.loads(cfg.get_json("connect/endpoints")) == connect
    assert json.loads(router.get_json("access_control/default_permission")) == "deny"
    assert json.loads(client.get_json("transport/auth/usrpwd/user")) == SERVER


def test_a_bad_credential_file_is_a_one_line_error(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"user": "robot-1", "password": "x", "role": "admin"}))
    with pytest.raises(ValueError, match="unknown bus credentials key"):
        bus_auth.read_credentials(path)
    with pytest.raises(ValueError, match="cannot read bus credentials"):
        bus_auth.read_credentials(tmp_path / "missing.json")


@pytest.mark.parametrize("credentials", [None, Credentials("robot-1", "not-the-password"),
                                         Credentials("admin", "admin")], ids=["none", "wrong-password", "unknown-user"])
def test_the_router_refuses_a_client_without_valid_credentials(router, credentials, monkeypatch):
    port, _ = router
    monkeypatch.delenv(bus_auth.CREDENTIALS_ENV, raising=False)
    with pytest.raises(ConnectionError):
        open_client(port, timeout_s=2.5, credentials=credentials)


def test_a_role_reaches_only_its_own_keys(router):
    port, run_dir = router
    seen = {role: Listener() for role in (SERVER, RECORDER, robot_role(2))}
    sessions = {role: open_client(port, credentials=run_credentials(run_dir, role)) for role in seen}
    robot1 = open_client(port, credentials=run_credentials(run_dir, robot_role(1)))
    robot1_spy = open_client(port, credentials=run_credentials(run_dir, robot_role(1)))  # another session
    recorder_put = open_client(port, credentials=run_credentials(run_dir, RECORDER))
    try:
        server, recorder, robot2 = (sessions[r] for r in (SERVER, RECORDER, robot_role(2)))
        subs = [server.declare_subscriber(KEYS.cmd("*"), seen[SERVER].sample),
                server.liveliness().declare_subscriber(KEYS.all_robots_alive(), seen[SERVER].token),
                recorder.declare_subscriber(KEYS.pred("*"), seen[RECORDER].sample),
                recorder.declare_subscriber(KEYS.progress(), seen[RECORDER].sample),
                robot2.declare_subscriber(KEYS.mem("*"), seen[robot_role(2)].sample),
                robot2.declare_subscriber(KEYS.control(), seen[robot_role(2)].sample),
                robot2.declare_subscriber(KEYS.state(2), seen[robot_role(2)].sample),
                robot2.liveliness().declare_subscriber(KEYS.server_alive(), seen[robot_role(2)].token)]
        spy = Listener()  # robot 1 asking for another robot's state and everyone's commands
        subs += [robot1_spy.declare_subscriber(KEYS.state(2), spy.sample),
                 robot1_spy.declare_subscriber(KEYS.cmd("*"), spy.sample)]
        time.sleep(SETTLE_S)
        for key in (KEYS.mem(2), KEYS.cmd(2), KEYS.pred(2), KEYS.control(), KEYS.state(2), KEYS.progress()):
            robot1.put(key, b"forged by robot 1")
        recorder_put.put(KEYS.pred(0), b"forged by the recorder")
        recorder_put.put(KEYS.control(), b"forged by the recorder")
        tokens = [robot1.liveliness().declare_token(KEYS.robot_alive(2)),
                  robot1.liveliness().declare_token(KEYS.server_alive())]
        for key in (KEYS.mem(1), KEYS.cmd(1), KEYS.pred(1)):  # its own keys: delivered
            robot1.put(key, b"genuine")
        tokens.append(robot1.liveliness().declare_token(KEYS.robot_alive(1)))
        server.put(KEYS.state(2), b"genuine")
        server.put(KEYS.control(), b"genuine")
        time.sleep(SETTLE_S)
        assert seen[SERVER].samples == [(KEYS.cmd(1), b"genuine")]
        assert seen[SERVER].tokens == [KEYS.robot_alive(1)]
        assert seen[RECORDER].samples == [(KEYS.pred(1), b"genuine")]
        assert sorted(seen[robot_role(2)].samples) == sorted([(KEYS.mem(1), b"genuine"), (KEYS.state(2), b"genuine"),
                                                              (KEYS.control(), b"genuine")])
        assert seen[robot_role(2)].tokens == []  # robot 1 cannot pose as the server
        assert spy.samples == []  # its subscriptions outside its own keys were refused
        for t in tokens:
            t.undeclare()
        for s in subs:
            s.undeclare()
    finally:
        for session in (*sessions.values(), robot1, robot1_spy, recorder_put):
            with closing(session):
                pass


def test_open_client_takes_the_credentials_named_by_the_environment(router, monkeypatch):
    port, run_dir = router
    monkeypatch.setenv(bus_auth.CREDENTIALS_ENV, str(bus_auth.credentials_file(run_dir, robot_role(3))))
    with closing(open_client(port, timeout_s=5.0)):
        pass
    monkeypatch.setenv(bus_auth.CREDENTIALS_ENV, str(run_dir / "no-such-file.json"))
    with pytest.raises(ValueError, match="cannot read bus credentials"):
        open_client(port, timeout_s=1.0)
