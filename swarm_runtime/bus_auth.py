"""Per-run bus credentials and the router's access-control policy (docs/runtime.md, "Bus access").

The launcher writes, before it starts anything, a private folder ``<run>/bus_auth/`` (mode 0700):
a random password per role (``robot-<i>``, ``server``, ``recorder``) from ``secrets``, the router's
Zenoh user-password dictionary, one credential file per role and the router's settings (the
dictionary's path and the access-control policy), every file mode 0600. ``swarm-run`` removes the
folder when the run ends. A process finds its credentials through ``CREDENTIALS_ENV`` (the path of
its file; ``bus.open_client`` reads it); a tool or test that opens its own client on a live run's
router takes a role's credentials with ``run_credentials(run_dir, role)``.

The policy (Zenoh ``access_control`` on the router, default deny) lets each role put, declare
liveliness tokens and subscribe only on the keys of ``bus.Keys`` it owns or needs; the router
delivers to a client only what that client's own (checked) subscriptions asked for.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
from dataclasses import dataclass
from pathlib import Path

from swarm_common.strict_keys import checked_fields

AUTH_FOLDER = "bus_auth"
CREDENTIALS_ENV = "SWARM_BUS_CREDENTIALS"  # path of the credential file of this process
SERVER, RECORDER = "server", "recorder"
PASSWORD_BYTES = 24  # 192 random bits per password
ROUTER_FILE = "router.json"
DICTIONARY_FILE = "dictionary.txt"
# Every message kind a Zenoh 1.x access-control rule can name.
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
WATCH = ["declare_liveliness_subscriber", "liveliness_query"]  # a liveliness subscriber with history


def robot_role(robot: int) -> str:
    """The role (Zenoh user name) of robot ``robot``."""
    return f"robot-{int(robot)}"


@dataclass(frozen=True, repr=False)
class Credentials:
    """One role's Zenoh user name and password (the password never appears in a repr)."""

    user: str
    password: str

    def __repr__(self) -> str:
        return f"Credentials(user={self.user!r}, password=<hidden>)"


def auth_folder(run_dir: Path | str) -> Path:
    return Path(run_dir) / AUTH_FOLDER


def credentials_file(run_dir: Path | str, role: str) -> Path:
    """Where the credential file of ``role`` lies while the run lasts."""
    return auth_folder(run_dir) / f"{role}.json"


def router_file(run_dir: Path | str) -> Path:
    """The router's settings: its dictionary file and access-control policy."""
    return auth_folder(run_dir) / ROUTER_FILE


def read_credentials(path: Path | str) -> Credentials:
    """The credentials in ``path``; ValueError (one line) if the file is missing or not one."""
    try:
        data = json.loads(Path(path).read_text())
        creds = Credentials(**checked_fields(Credentials, data, what="bus credentials"))
    except (OSError, ValueError, TypeError) as exc:
        raise ValueError(f"cannot read bus credentials {path}: {exc}") from None
    if not (isinstance(creds.user, str) and isinstance(creds.password, str) and creds.user and creds.password):
        raise ValueError(f"cannot read bus credentials {path}: user and password must be non-empty strings")
    return creds


def run_credentials(run_dir: Path | str, role: str) -> Credentials:
    """The credentials of ``role`` (``robot_role(i)``, ``SERVER`` or ``RECORDER``) of the live run in
    ``run_dir``: for tools and tests that open their own client on the run's router."""
    return read_credentials(credentials_file(run_dir, role))


def credentials_from_environment() -> Credentials | None:
    """The credentials named by ``CREDENTIALS_ENV``, None if it is not set."""
    path = os.environ.get(CREDENTIALS_ENV)
    return read_credentials(path) if path else None


def access_control(run_id: str, robots: list[int]) -> dict:
    """The router's Zenoh ``access_control`` section for a run with robot ids ``robots``."""
    from swarm_runtime.bus import Keys  # imports zenoh: not needed to read or remove credentials

    keys = Keys(run_id)
    rules, policies = [], []

    def allow(rule_id: str, messages: list[str], key_exprs: list[str], flow: str = "ingress") -> str:
        rules.append({"id": rule_id, "messages": messages, "flows": [flow], "permission": "allow",
                      "key_exprs": key_exprs})
        return rule_id

    robot_roles = [robot_role(i) for i in robots]
    # A client receives only what its own subscriptions (checked on ingress) asked for.
    policies.append({"rules": [allow("deliver", ALL_MESSAGES, [f"{keys.root}/**"], flow="egress")],
                     "subjects": [SERVER, RECORDER, *robot_roles]})
    policies.append({"rules": [
        allow("server-puts", ["put"], [keys.state("*"), keys.control(), keys.progress()]),
        allow("server-token", ["liveliness_token"], [keys.server_alive()]),
        allow("server-subscribes", ["declare_subscriber"], [keys.cmd("*")]),
        allow("server-watches", WATCH, [keys.all_robots_alive(), keys.recorder_alive()]),
    ], "subjects": [SERVER]})
    policies.append({"rules": [
        allow("recorder-token", ["liveliness_token"], [keys.recorder_alive()]),
        allow("recorder-subscribes", ["declare_subscriber"], [keys.pred("*"), keys.progress()]),
        allow("recorder-watches", WATCH, [keys.all_robots_alive()]),
    ], "subjects": [RECORDER]})
    if robot_roles:
        policies.append({"rules": [
            allow("robot-subscribes", ["declare_subscriber"], [keys.control(), keys.mem("*")]),
            allow("robot-watches", WATCH, [keys.all_robots_alive(), keys.server_alive()]),
        ], "subjects": robot_roles})
    for i, role in zip(robots, robot_roles):
        policies.append({"rules": [
            allow(f"{role}-puts", ["put"], [keys.mem(i), keys.cmd(i), keys.pred(i)]),
            allow(f"{role}-token", ["liveliness_token"], [keys.robot_alive(i)]),
            allow(f"{role}-state", ["declare_subscriber"], [keys.state(i)]),
        ], "subjects": [role]})
    subjects = [{"id": role, "usernames": [role]} for role in (SERVER, RECORDER, *robot_roles)]
    for n, policy in enumerate(policies):
        policy["id"] = f"policy-{n}"
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def write_run_credentials(run_dir: Path | str, run_id: str, robots: list[int]) -> Path:
    """Fresh credentials for a run's roles and the router's settings in ``<run_dir>/bus_auth/``;
    returns the folder. FileExistsError if it exists (credentials are never reused)."""
    folder = auth_folder(run_dir)
    folder.mkdir(mode=0o700)
    roles = [SERVER, RECORDER, *(robot_role(i) for i in robots)]
    passwords = {role: secrets.token_urlsafe(PASSWORD_BYTES) for role in roles}
    _write_private(folder / DICTIONARY_FILE, "".join(f"{role}:{pw}\n" for role, pw in passwords.items()))
    for role, password in passwords.items():
        _write_private(credentials_file(run_dir, role), json.dumps({"user": role, "password": password}))
    router = {"dictionary_file": str((folder / DICTIONARY_FILE).resolve()),
              "access_control": access_control(run_id, list(robots))}
    _write_private(router_file(run_dir), json.dumps(router))
    return folder


def read_router_settings(path: Path | str) -> dict:
    """The router's settings written by ``write_run_credentials``; ValueError (one line) if not."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read the router's bus settings {path}: {exc}") from None
    if not isinstance(data, dict) or set(data) != {"dictionary_file", "access_control"}:
        raise ValueError(f"{path}: not the router's bus settings (keys dictionary_file, access_control)")
    return data


def remove_run_credentials(run_dir: Path | str) -> None:
    """Delete the run's credential folder (nothing if there is none)."""
    shutil.rmtree(auth_folder(run_dir), ignore_errors=True)


def environment_for(run_dir: Path | str | None, role: str, env: dict) -> dict:
    """``env`` with ``CREDENTIALS_ENV`` naming ``role``'s file (removed when ``run_dir`` is None:
    a run without bus authentication)."""
    env = {k: v for k, v in env.items() if k != CREDENTIALS_ENV}
    if run_dir is not None:
        env[CREDENTIALS_ENV] = str(credentials_file(run_dir, role).resolve())
    return env


@contextlib.contextmanager
def credentials_in_environment(run_dir: Path | str | None, role: str):
    """Point this process's ``CREDENTIALS_ENV`` at ``role``'s file for the block (a child forked
    inside it inherits that), then restore it."""
    before = os.environ.get(CREDENTIALS_ENV)
    os.environ.pop(CREDENTIALS_ENV, None)
    if run_dir is not None:
        os.environ[CREDENTIALS_ENV] = str(credentials_file(run_dir, role).resolve())
    try:
        yield
    finally:
        os.environ.pop(CREDENTIALS_ENV, None)
        if before is not None:
            os.environ[CREDENTIALS_ENV] = before


def _write_private(path: Path, text: str) -> None:
    """Write a new file only its owner can read (mode 0600 whatever the umask)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(text)
