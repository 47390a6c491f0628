"""Acceptance: a hostile local client against a live lockstep `swarm-run` with clean faults (no
credentials; robot 1's credentials posing as robot 2 and as the server, stop included; robot 1's and
robot 3's genuine memories replayed) changes nothing: the run completes and its predictions and
statistics equal those of a clean run of the same seed, bitwise."""

from __future__ import annotations

import copy
import json
import threading
import time

import numpy as np
import pytest

from swarm_runtime import codec
from swarm_runtime.bus import closing, open_client
from swarm_runtime.bus_auth import robot_role
from swarm_runtime.record import load_record
from swarm_runtime.wire_spec import WireSpec
from test_runtime_support import swarm  # noqa: F401  (fixture)

WIRE = WireSpec.default()
ARGS = ("--robots", "5", "--faults", "clean", "--clock", "lockstep", "--steps", "300", "--seed", "4")
# Figures of a run that depend on the host's timing, not on what the swarm computed; and the
# counters of refused messages (the hostile run's replays are counted there, and only there).
TIMING = ("run_id", "memory_latency_ms", "real_time_factor", "wall_s", "startup_s")
REFUSALS = ("rejected", "rejected_by_reason")


class Capture:
    """Genuine memories seen on the bus, by key."""

    def __init__(self):
        self.lock = threading.Lock()
        self.by_key: dict[str, list[bytes]] = {}

    def take(self, sample) -> None:
        with self.lock:
            self.by_key.setdefault(str(sample.key_expr), []).append(sample.payload.to_bytes())

    def of(self, key: str) -> list[bytes]:
        with self.lock:
            return list(self.by_key.get(key, []))


def _comparable(summary: dict) -> dict:
    s = copy.deepcopy(summary)
    for key in TIMING:
        s.pop(key)
    for key in REFUSALS:
        s["messages"].pop(key)
    return s


def test_a_hostile_client_changes_nothing_in_a_live_run(swarm):
    clean, hostile = swarm("clean", *ARGS), swarm("hostile", *ARGS)  # concurrently
    hostile.pids()  # the credentials exist once the children do
    cfg = json.loads((hostile.out / "config.json").read_text())
    port, rh = cfg["port"], codec.run_hash(cfg["run_id"])
    from swarm_runtime.bus import Keys

    keys = Keys(cfg["run_id"])
    capture = Capture()
    spy = hostile.client(robot_role(1))  # robot 1 may read every memory: it records them for replay
    attacker = hostile.client(robot_role(1))
    with closing(spy), closing(attacker):
        sub = spy.declare_subscriber(keys.mem("*"), capture.take)
        hostile.wait_for(hostile.saved_steps, what="10 model steps")
        forged_mem = codec.encode_memory(rh, 2, 0, 40, time.time_ns(), np.ones(WIRE.memory_width, dtype=np.float32),
                                         spec=WIRE)
        for _ in range(3):
            attacker.put(keys.mem(2), forged_mem)  # robot 1 posing as robot 2: refused by the router
            attacker.put(keys.cmd(2), codec.encode_command(rh, 2, 0, 40, np.ones(2), True))
            attacker.put(keys.control(), json.dumps({"kind": "stop", "run": cfg["run_id"]}))  # as the server
            for payload in capture.of(keys.mem(1)):  # its own genuine memories again: refused as replays
                attacker.put(keys.mem(1), payload)
            for payload in capture.of(keys.mem(3)):  # robot 3's genuine memories: refused by the router
                attacker.put(keys.mem(3), payload)
            time.sleep(0.2)
        with pytest.raises(ConnectionError):  # no credentials: no session at all
            open_client(port, timeout_s=2.5)
        replayed = len(capture.of(keys.mem(1)))
        sub.undeclare()
    assert replayed > 0, "nothing was captured to replay"
    assert hostile.proc.poll() is None, "the run ended before the attack was over (make it longer)"

    for run in (clean, hostile):
        rc, _, err = run.finish()
        assert rc == 0, err[-2000:]
    a, b = clean.summary(), hostile.summary()
    assert b["episodes_completed"] == 1 and b["episodes"][0]["frames"] == 301 and not b["aborted"]
    assert a["messages"]["rejected"] == 0 and a["repeatable"] and b["repeatable"]
    by_reason = b["messages"]["rejected_by_reason"]
    assert set(by_reason) == {"replayed"} and by_reason["replayed"] > 0, by_reason  # nothing else got through
    assert _comparable(a) == _comparable(b)

    ra, rb = load_record(clean.out), load_record(hostile.out)
    for key, value in ra.episodes[0].items():
        np.testing.assert_array_equal(value, rb.episodes[0][key], err_msg=key)
    np.testing.assert_array_equal(ra.z_hat, rb.z_hat)
    np.testing.assert_array_equal(ra.pred_used, rb.pred_used)
    np.testing.assert_array_equal(ra.predicted, rb.predicted)
