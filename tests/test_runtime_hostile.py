"""The runtime against hostile input and a launcher that dies: well-formed but wrong bus messages,
bad flags and folders, absent robots, process groups, kill -9 of `swarm-run`."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from swarm_runtime import codec, lifeline
from swarm_runtime.bus import closing
from swarm_runtime.bus_auth import SERVER, robot_role
from swarm_runtime.run_cli import _check_display, main as swarm_run_main
from swarm_runtime.wire_spec import WireSpec
from test_runtime_support import pid_alive, swarm  # noqa: F401  (fixture)

WIRE = WireSpec.default()


def _state(rh: int, robot: int, episode: int, step: int) -> bytes:
    empty = np.zeros((0, 2), dtype=np.float32)
    return codec.encode_state(rh, robot, episode, step, np.ones(WIRE.obs_width, dtype=np.float32), [], empty,
                              empty, empty, [], False, spec=WIRE)


def test_well_formed_but_wrong_messages_are_rejected_and_counted(swarm):
    run = swarm("hostile", "--robots", "5", "--faults", "clean", "--steps", "80")
    port, keys, rh = run.started_bus()
    z = np.zeros(WIRE.z_size, dtype=np.float32)
    # Each message goes out with the credentials of the role that may publish on its key (the router
    # refuses every other sender, tests/test_bus_access.py): the receivers' own checks are tested here.
    server, robot0, robot1, robot2 = (run.client(role) for role in (SERVER, *map(robot_role, (0, 1, 2))))
    with closing(server), closing(robot0), closing(robot1), closing(robot2):
        server.put(keys.state(0), _state(rh, 0, -5, 3))  # negative episode (crashed the robot)
        server.put(keys.state(0), _state(rh, 0, 2**40, 3))  # far-future episode (reset the robot)
        server.put(keys.state(1), _state(rh, 1, 0, 10**6))  # step outside the run
        robot2.put(keys.mem(2), codec.encode_memory(rh, 2, 7, 3, 0, np.zeros(64, dtype=np.float32), spec=WIRE))
        server.put(keys.progress(), json.dumps({"kind": "step"}))  # aborted the launcher
        server.put(keys.progress(), b"\xff not json")
        for step in range(5):  # robot 0's predictions published on robot 1's key
            robot1.put(keys.pred(1), codec.encode_prediction(rh, 0, 0, step, z, np.ones(WIRE.obs_width),
                                                             [], [], np.zeros(64), spec=WIRE))
        robot0.put(keys.pred(0), b"\0" * (codec.MAX_BYTES["pred"] + 1))
        token = robot0.liveliness().declare_token(keys.robot_alive(99))  # made the server wait; now refused
        time.sleep(0.5)
        token.undeclare()
    rc, out, err = run.finish()
    assert rc == 0, err[-2000:]
    assert "Traceback" not in err
    s = run.summary()
    assert s["episodes_completed"] == 1 and not s["dead_robots"]
    by_reason = s["messages"]["rejected_by_reason"]
    assert by_reason.get("out_of_range", 0) >= 4, by_reason  # 3 states + >= 1 memory receiver
    # No role may declare robot 99's token: the router refuses it (the server's own check of such a
    # token: tests/test_robot_addressing.py).
    assert by_reason.get("unknown_robot_token", 0) == 0, by_reason
    assert by_reason.get("progress", 0) == 2 and by_reason.get("oversized_prediction", 0) == 1, by_reason
    assert s["messages"]["predictions_rejected"] == 5  # the spoofed ones, by key
    assert s["predictions"]["recorded"] == s["predictions"]["published"]
    assert s["commands"]["missing"] == 0  # nobody waited on robot 99


def test_a_closed_stderr_does_not_stop_the_run(swarm):
    # `swarm-run ... 2>&1 | head -c 20`: the progress line met a broken pipe and the run died at
    # once. Here stderr's reader is gone before the run starts.
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        run = swarm("stderr", "--robots", "5", "--faults", "clean", "--steps", "30", quiet=False, stderr=write_end)
    finally:
        os.close(write_end)
    rc, out, _ = run.finish()
    assert rc == 0, out
    assert "1 episode(s) completed" in out and run.summary()["episodes_completed"] == 1


def test_absent_robot_is_not_waited_for(swarm):
    run = swarm("absent", "--robots", "5", "--faults", "clean", "--steps", "5", "--absent", "3",
                "--startup-timeout", "30")
    rc, out, err = run.finish()
    assert rc == 0, err[-2000:]
    server = json.loads((run.out / "server.json").read_text())
    assert server["startup_s"] < 15.0, server["startup_s"]  # the old server waited the full 30 s
    assert run.summary()["never_started"] == [3]


def test_children_have_own_process_groups_and_leave_after_kill_9_of_the_launcher(swarm):
    run = swarm("orphans", "--robots", "5", "--faults", "clean", "--steps", "2000")
    pids = run.pids()
    run.wait_for(run.saved_steps, what="10 model steps")
    children = [pids["router"], pids["server"], *pids["robots"].values()]
    launcher_group = os.getpgid(run.proc.pid)
    # A terminal Ctrl-C goes to the launcher's group only; the launcher then stops the children.
    assert all(os.getpgid(pid) not in (launcher_group,) for pid in children)
    os.kill(run.proc.pid, signal.SIGKILL)
    run.proc.wait(5)
    t_kill = time.monotonic()
    while any(pid_alive(pid) for pid in children) and time.monotonic() - t_kill < 15:
        time.sleep(0.1)
    left = [pid for pid in children if pid_alive(pid)]
    assert not left, f"still running {time.monotonic() - t_kill:.1f} s after the launcher died: {left}"


@pytest.mark.parametrize("flags, message", [
    (["--deadline", "-1"], "--deadline"),
    (["--deadline", "nan"], "--deadline"),
    (["--startup-timeout", "0"], "--startup-timeout"),
    (["--seed", "-1"], "--seed"),
    (["--steps", "200000"], "--steps"),
    (["--episodes", "1000", "--steps", "100000"], "GiB"),
    (["--faults", "loss", "--skip-prob", "0.5"], "asynchronous"),
    (["--burst", "--loss-prob", "0.3"], "--loss-prob has no effect with --burst"),
    (["--faults", "loss", "--ge-loss-bad", "0.9", "--ge-p-bad-good", "0.1"], "--ge-p-bad-good --ge-loss-bad only apply"),
    (["--robots", "4"], "--robots 4 must lie in [5, 512] with --graph small_world"),  # the default graph, named
    (["--robots", "2", "--graph", "ring"], "the ring graph needs at least 3 robots"),
])
def test_bad_flags_are_one_line_errors(capsys, tmp_path, flags, message):
    out = tmp_path / "run"
    assert swarm_run_main(["--robots", "5", "--out", str(out), *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("swarm-run: error:") and message in err[0], err
    assert not out.exists()


def test_gui_without_a_display_is_refused_before_anything_starts(capsys, tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    out = tmp_path / "run"
    code = swarm_run_main(["--robots", "5", "--gui", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    if sys.platform.startswith("linux"):
        assert code == 2 and len(err) == 1 and "--gui needs a display" in err[0], err
        assert not out.exists()
    _check_display(True, "linux", {"DISPLAY": ":0"})  # a display: accepted
    _check_display(True, "darwin", {})  # macOS opens its window without X
    _check_display(False, "linux", {})


def test_out_folder_is_never_reused_or_clobbered(capsys, tmp_path):
    a_file = tmp_path / "file"
    a_file.write_text("keep me")
    full = tmp_path / "full"
    full.mkdir()
    (full / "agent.pt").write_bytes(b"earlier work")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    cases = [(["--out", str(a_file)], "not a folder"), (["--out", str(a_file / "sub")], "not a folder"),
             (["--out", str(full)], "not empty"),
             (["--out", str(tmp_path / "new"), "--agent", str(garbage)], "not a torch checkpoint")]
    for flags, message in cases:
        assert swarm_run_main(["--robots", "5", *flags]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
    assert a_file.read_text() == "keep me" and (full / "agent.pt").read_bytes() == b"earlier work"
    assert not (tmp_path / "new").exists()  # a bad --agent leaves no folder that blocks a retry


def test_a_stop_signal_is_held_until_the_start_phase_ends():
    with pytest.raises(KeyboardInterrupt):
        with lifeline.stop_signals_held():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
            reached = True  # not interrupted inside the block
    assert reached
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handlers restored
    with lifeline.stop_signals_held():  # and nothing is raised when no signal came
        pass


def test_watch_launcher_stops_a_child_whose_launcher_died(tmp_path):
    # launcher (a shell that exits at once) -> child python that watches it
    code = ("import time, signal, sys; from swarm_runtime.lifeline import watch_launcher; "
            "signal.signal(signal.SIGTERM, lambda *_: sys.exit(7)); "
            "assert watch_launcher(0.05) is not None; time.sleep(30)")
    script = tmp_path / "launcher.sh"
    script.write_text(f'export {lifeline.LAUNCHER_PID_ENV}=$$\n'
                      f'"{sys.executable}" -c "{code}" > /dev/null 2>&1 &\necho $!\nsleep 0.5\n')
    proc = subprocess.run(["sh", str(script)], capture_output=True, text=True, timeout=30)
    child = int(proc.stdout.split()[0])
    t0 = time.monotonic()
    while pid_alive(child) and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    assert not pid_alive(child), "the child outlived its launcher"
