"""Reliability of the distributed runtime: dead / missing robots, dead server or router, garbage
on the bus, two runs at once, lockstep repeatability. Small swarms, few steps."""

from __future__ import annotations

import json
import os
import signal
import time

import msgpack
import numpy as np
import pytest

from swarm_runtime import codec
from swarm_runtime.bus import closing
from swarm_runtime.bus_auth import SERVER, robot_role
from swarm_runtime.faults import FaultModel
from swarm_runtime.record import load_record
from swarm_runtime.wire_spec import WireSpec
from test_runtime_support import pid_alive, swarm  # noqa: F401  (fixture)

WIRE = WireSpec.default()


def test_killed_robot_and_robot_that_never_starts(swarm):
    run = swarm("kill", "--robots", "6", "--faults", "clean", "--steps", "30", "--absent", "5",
                "--startup-timeout", "2", "--deadline", "1")
    pids = run.pids()
    assert "5" not in pids["robots"]
    run.wait_for(run.saved_steps, what="10 model steps")
    os.kill(pids["robots"]["2"], signal.SIGKILL)
    rc, out, err = run.finish()
    assert rc == 0, err[-2000:]
    s = run.summary()
    assert s["episodes_completed"] == 1
    assert list(s["dead_robots"]) == ["2"] and s["never_started"] == [5]
    assert "never started: [5]" in out and "died" in out
    assert "task=flocking, graph=small_world, controller=cs-jepa, faults=clean, clock=lockstep" in out
    assert s["repeatable"] is False and "not repeatable" in out  # when the robot died is timing
    ep = load_record(run.out).episodes[0]
    assert ep["positions"].shape[0] == 31
    assert not ep["active"][-1, 2] and not ep["active"][-1, 5] and ep["active"][-1, [0, 1, 3, 4]].all()


@pytest.mark.parametrize("victim", ["server", "router"])
def test_server_or_router_death_stops_every_robot(swarm, victim):
    run = swarm(victim, "--robots", "5", "--faults", "clean", "--steps", "400")
    pids = run.pids()
    run.wait_for(run.saved_steps, what="10 model steps")
    os.kill(pids[victim], signal.SIGKILL)
    t_kill = time.monotonic()
    robots = list(pids["robots"].values())
    while any(pid_alive(p) for p in robots) and time.monotonic() - t_kill < 10:
        time.sleep(0.05)
    exit_s = time.monotonic() - t_kill
    assert not any(pid_alive(p) for p in robots)
    assert exit_s < 5.0, f"robots took {exit_s:.1f} s to exit"
    rc, _, err = run.finish(60)
    assert "Traceback" not in err
    rec = load_record(run.out)  # the partial record is valid
    assert len(rec.episodes) == 1 and 11 <= rec.episodes[0]["positions"].shape[0] < 401
    assert np.isfinite(rec.episodes[0]["positions"]).all()
    assert run.summary()["episodes_completed"] == 0


def test_garbage_on_the_bus_is_rejected_and_counted(swarm):
    run = swarm("garbage", "--robots", "5", "--faults", "clean", "--steps", "50")
    port, keys, rh = run.started_bus()
    h = np.zeros(64, dtype=np.float32)
    bad_mem = [
        os.urandom(280),  # random bytes
        msgpack.packb([codec.SCHEMA_VERSION, "mem", rh, 1, 0, 20, 0, b"\0" * 12]),  # wrong length
        codec.encode_memory(rh, 1, 0, 20, 0, h, spec=WIRE)[:-256] + b"\xc4\x00",  # torn
        msgpack.packb([codec.SCHEMA_VERSION, "mem", rh, 1, 0, 20, 0,
                       np.full(64, np.nan, dtype="<f4").tobytes()]),  # NaN
        codec.encode_memory(rh, 3, 0, 20, 0, h, spec=WIRE),  # spoofed sender (published on mem/1)
        codec.encode_memory(codec.run_hash("another-run"), 1, 0, 20, 0, h, spec=WIRE),  # other run
        os.urandom(1 << 20),  # 1 MB
    ]
    # Each key's garbage goes out with the credentials of the role that may publish there (the
    # router refuses every other sender): the receivers' own checks are tested here.
    robot1, server, robot2 = (run.client(role) for role in (robot_role(1), SERVER, robot_role(2)))
    with closing(robot1), closing(server), closing(robot2):
        for payload in bad_mem:
            robot1.put(keys.mem(1), payload)
        for session, target in ((server, keys.state(0)), (robot2, keys.cmd(2))):
            session.put(target, os.urandom(64))
            session.put(target, os.urandom(1 << 20))
        robot2.put(keys.cmd(2), codec.encode_command(rh, 4, 0, 5, np.zeros(2), False))  # spoofed
        time.sleep(0.3)
    rc, _, err = run.finish()
    assert rc == 0, err[-2000:]
    s = run.summary()
    assert s["episodes_completed"] == 1
    by_reason = s["messages"]["rejected_by_reason"]
    # every neighbour of robot 1 saw all 7 bad memories; robot 0 and the server 2 + 3 more
    assert s["messages"]["rejected"] >= 7 + 2 + 3
    for reason in ("not_msgpack", "bad_length", "non_finite", "sender_mismatch", "other_run", "oversized"):
        assert by_reason.get(reason, 0) > 0, by_reason


def test_lockstep_same_seed_identical_records_and_no_cross_talk(swarm):
    args = ("--robots", "5", "--faults", "combined", "--steps", "30", "--seed", "3")
    runs = [swarm("a", *args), swarm("b", *args)]  # concurrently: also checks isolation
    for run in runs:
        rc, _, err = run.finish()
        assert rc == 0, err[-2000:]
    cfgs = [json.loads((r.out / "config.json").read_text()) for r in runs]
    assert cfgs[0]["run_id"] != cfgs[1]["run_id"] and cfgs[0]["port"] != cfgs[1]["port"]
    for r in runs:  # first: a run that timed out waiting is not expected to repeat
        s = r.summary()
        assert s["lockstep_wait_timeouts"] == 0 and s["repeatable"] is True
        assert s["messages"]["rejected"] == 0  # nothing of the other run got through
        assert s["messages"]["dropped"] > 0
    a, b = (load_record(r.out) for r in runs)
    for key, value in a.episodes[0].items():
        np.testing.assert_array_equal(value, b.episodes[0][key], err_msg=key)
    np.testing.assert_array_equal(a.z_hat, b.z_hat)
    np.testing.assert_array_equal(a.pred_used, b.pred_used)
    # every step the fault model does not skip is in the record, the last one included
    cfg = a.config
    faults = FaultModel(cfg.fault, cfg.seed, 0, cfg.steps, cfg.ticks_per_step)
    scheduled = np.array([[not faults.skips(i, t) for i in range(cfg.robots)] for t in range(cfg.steps)])
    np.testing.assert_array_equal(a.predicted[0], scheduled)
    assert scheduled.sum() > 0 and (~scheduled).sum() > 0  # combined faults: some skipped steps


def test_record_holds_every_published_prediction_at_16_robots(swarm):
    # 16 robots' 9 kB predictions in bursts once overflowed the recorder link (Zenoh's default
    # congestion control drops): the record must hold every prediction a robot published.
    run = swarm("complete", "--robots", "16", "--faults", "combined", "--steps", "80")
    rc, out, err = run.finish()
    assert rc == 0, err[-2000:]
    s = run.summary()
    assert s["predictions"]["published"] == 16 * 80 - sum(r["skipped"] for r in load_record(run.out).robots.values())
    assert s["predictions"]["recorded"] == s["predictions"]["published"], s["predictions"]
    assert "predictions recorded" in out and "incomplete" not in out


def test_ctrl_c_stops_every_process(swarm):
    run = swarm("ctrlc", "--robots", "5", "--faults", "loss", "--steps", "400")
    pids = run.pids()
    run.wait_for(run.saved_steps, what="10 model steps")
    os.kill(run.proc.pid, signal.SIGINT)  # the launcher only, as a terminal would (plus its children)
    rc, _, err = run.finish(30)
    assert rc == 130, err[-2000:]
    assert "interrupted" in err and "Traceback" not in err
    everyone = [pids["router"], pids["server"], *pids["robots"].values()]
    assert not any(pid_alive(p) for p in everyone)
    assert load_record(run.out).episodes  # the partial record is still readable


def test_realtime_clock_paces_model_steps_and_counts_late_commands(swarm):
    run = swarm("rt", "--robots", "5", "--faults", "loss", "--clock", "realtime", "--steps", "40")
    pids = run.pids()
    run.wait_for(run.saved_steps, what="10 model steps")
    os.kill(pids["robots"]["2"], signal.SIGSTOP)  # robot 2 misses ~5 command deadlines ...
    time.sleep(0.5)
    os.kill(pids["robots"]["2"], signal.SIGCONT)  # ... then catches up (its token never lapsed)
    rc, _, err = run.finish()
    assert rc == 0, err[-2000:]
    server = json.loads((run.out / "server.json").read_text())
    assert server["ticks"] == 4 * 40 and server["expected_commands"] == 5 * 40
    # paced: the 40 steps cannot take less than their 4 s of simulated time
    assert server["stepping_wall_s"] >= 4.0 and server["real_time_factor"] <= 1.0
    assert 3 <= server["missing_commands"] <= server["expected_commands"] // 2, server["missing_commands"]
    assert not server["deaths"]
    summary = run.summary()
    assert summary["clock"] == "realtime"
    assert summary["late_command_share"] == server["missing_commands"] / server["expected_commands"]
    assert summary["commands"]["missing"] == server["missing_commands"]
    rec = load_record(run.out)
    assert rec.episodes[0]["positions"].shape[0] == 40 + 1  # frame 0 + one frame per model step
