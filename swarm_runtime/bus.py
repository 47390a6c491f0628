"""Zenoh plumbing: one router, every other process a client, all on tcp/127.0.0.1:PORT.

Multicast scouting and gossip are off and endpoints explicit (peer mode does not scale past a few
dozen processes). With the run's bus settings (``bus_auth``) the router admits only clients with a
valid user name and password and applies the run's access-control policy. ``Keys`` builds every
key of a run under ``csjepa/<run_id>/``. ``open_client`` returns a session that the caller must
close (``closing`` does it): a callback subscriber left open hangs the interpreter at exit. Never
fork a process after opening a session in it.
"""

from __future__ import annotations

import contextlib
import functools
import json
import socket
import time

import zenoh


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def endpoint(port: int) -> str:
    """The one Zenoh endpoint of a run."""
    return f"tcp/127.0.0.1:{port}"


def _base_config(mode: str) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    # Loopback TCP, small messages: shared memory off saves ~16 MB of private memory per session
    # (measured with psutil USS), ~1.7 GB at N = 108 robot processes.
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    return cfg


def router_config(port: int, settings: dict | None = None) -> zenoh.Config:
    """Config of the run's router: listens on the run endpoint only. ``settings``
    (``bus_auth.read_router_settings``): admit only the users of its dictionary file and apply its
    access-control policy; None: any local client, everything allowed."""
    cfg = _base_config("router")
    if settings is not None:
        cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(settings["dictionary_file"]))
        cfg.insert_json5("access_control", json.dumps(settings["access_control"]))
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint(port)]))
    # A Zenoh router stamps every data message it forwards with its HLC time by default; nothing
    # here reads sample timestamps (latency uses the sender's clock in the message), so the router
    # forwards ~1000 messages per model step at N = 108 without that work.
    cfg.insert_json5("timestamping/enabled", "false")
    return cfg


def client_config(port: int, credentials=None) -> zenoh.Config:
    """Config of a client: connects to the run's router, listens nowhere; ``credentials``
    (``bus_auth.Credentials``) identify it to a router that asks for them."""
    cfg = _base_config("client")
    if credentials is not None:
        cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(credentials.user))
        cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(credentials.password))
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint(port)]))
    cfg.insert_json5("listen/endpoints", "[]")
    # Fail fast if the router is not there (instead of retrying forever); a loopback handshake takes
    # milliseconds, and open_client retries within its own deadline. A router that dies during the
    # handshake otherwise holds the caller for the whole timeout.
    cfg.insert_json5("connect/timeout_ms", "2000")
    cfg.insert_json5("connect/exit_on_failure", "true")
    return cfg


def port_open(port: int) -> bool:
    """Whether something accepts TCP connections on 127.0.0.1:``port`` right now."""
    with socket.socket() as sock:
        sock.settimeout(0.2)
        return sock.connect_ex(("127.0.0.1", port)) == 0


def open_client(port: int, timeout_s: float = 10.0, give_up=None, credentials=None) -> zenoh.Session:
    """Open a client session to the router on ``port``, retrying for up to ``timeout_s`` (or until
    ``give_up()`` is true) while the router starts; ConnectionError after that (also when the router
    refuses the credentials: Zenoh reports that as a connect timeout).

    ``credentials`` (``bus_auth.Credentials``): None takes those of the file named by
    ``bus_auth.CREDENTIALS_ENV`` if that is set (how the launcher hands each child its own), else none.

    Zenoh is only asked once the port accepts connections: against a closed port each attempt
    waited out the whole connect timeout, so a router that died at start-up kept every process
    retrying for minutes."""
    if credentials is None:
        from swarm_runtime.bus_auth import credentials_from_environment

        credentials = credentials_from_environment()
    config = functools.partial(client_config, port, credentials)
    deadline = time.monotonic() + timeout_s
    last: Exception | str = "nothing listens on the port"
    while not (give_up is not None and give_up()):
        if port_open(port):
            try:
                return zenoh.open(config())
            except zenoh.ZError as exc:  # the router is not ready (or went away meanwhile)
                last = exc
        if time.monotonic() >= deadline:
            break
        time.sleep(0.1)
    raise ConnectionError(f"cannot reach the Zenoh router on {endpoint(port)}: {last}")


def declare_data_publisher(session: zenoh.Session, key: str):
    """Publisher of run data (states, commands, memories, predictions, control): congestion control BLOCK.

    Zenoh's default (DROP) gives a message only ~1 ms to find room in a full transmit queue; a
    burst of 9 kB predictions towards the recorder overflowed it and ~0.5 % of them were lost at
    N = 16. Network faults are the fault model's business (applied at the receiver), so the bus
    itself must not drop anything: a full queue makes the sender wait instead.
    """
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


@contextlib.contextmanager
def closing(session: zenoh.Session):
    """Close the session on exit whatever happens."""
    try:
        yield session
    finally:
        with contextlib.suppress(Exception):
            session.close()


class Keys:
    """Key expressions of one run (docs/runtime.md, "Bus")."""

    def __init__(self, run_id: str):
        self.run_id = run_id
        self.root = f"csjepa/{run_id}"

    def state(self, robot: int | str) -> str:
        """Server -> robot: own observation and sensed neighbours."""
        return f"{self.root}/state/{robot}"

    def mem(self, robot: int | str) -> str:
        """Robot -> neighbours: its memory."""
        return f"{self.root}/mem/{robot}"

    def cmd(self, robot: int | str) -> str:
        """Robot -> server: its command."""
        return f"{self.root}/cmd/{robot}"

    def pred(self, robot: int | str) -> str:
        """Robot -> recorder: its collective prediction."""
        return f"{self.root}/pred/{robot}"

    def control(self) -> str:
        """Server -> everyone: run-level control (episode start / end of run)."""
        return f"{self.root}/control"

    def progress(self) -> str:
        """Server -> launcher: one small JSON per model step (progress line, liveness)."""
        return f"{self.root}/progress"

    def robot_alive(self, robot: int | str) -> str:
        """Liveliness token of a robot."""
        return f"{self.root}/alive/robot/{robot}"

    def server_alive(self) -> str:
        """Liveliness token of the server."""
        return f"{self.root}/alive/server"

    def recorder_alive(self) -> str:
        """Liveliness token of the launcher's recorder (the server starts only once it exists)."""
        return f"{self.root}/alive/recorder"

    def all_robots_alive(self) -> str:
        """Liveliness key expression matching every robot token."""
        return f"{self.root}/alive/robot/*"


def key_index(key: object) -> int | None:
    """The trailing robot index of a key (``.../mem/7`` -> 7), None if the last chunk is not one.

    Only the canonical spelling counts (ASCII digits, no leading zero), so ``.../03`` or a
    non-ASCII digit cannot alias robot 3: another process could otherwise declare and drop such a
    token and make a live robot look dead."""
    tail = str(key).rsplit("/", 1)[-1]
    canonical = tail.isascii() and tail.isdigit() and (tail == "0" or not tail.startswith("0"))
    return int(tail) if canonical else None


def run_router(port: int, settings_file: str | None = None) -> int:
    """Process body of the run's router: serve until SIGINT / SIGTERM, then close. ``settings_file``:
    the run's bus settings (``bus_auth.router_file``), None for a router that admits anyone."""
    import signal
    import threading

    from swarm_runtime.lifeline import unblock_stop_signals, watch_launcher

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    unblock_stop_signals()
    watch_launcher()  # nothing else would ever stop a router whose launcher was killed
    settings = None
    if settings_file is not None:
        from swarm_runtime.bus_auth import read_router_settings

        settings = read_router_settings(settings_file)
    session = zenoh.open(router_config(port, settings))
    with closing(session):
        while not stop.wait(0.2):
            pass
    return 0


if __name__ == "__main__":
    import sys

    if len(sys.argv) not in (3, 4) or sys.argv[1] != "--router" or not sys.argv[2].isdigit():
        print("usage: python -m swarm_runtime.bus --router PORT [BUS_SETTINGS_FILE]", file=sys.stderr)
        sys.exit(2)
    sys.exit(run_router(int(sys.argv[2]), sys.argv[3] if len(sys.argv) == 4 else None))
