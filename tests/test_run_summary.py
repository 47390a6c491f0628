"""The run summary, record reader, replay plot, progress line and a robot's stats file, on
hand-built run records: every figure from the right counter, in the right unit."""

from __future__ import annotations

import json
import time

import msgpack
import numpy as np
import pytest

from physics_server.observation import ACTIVE_CHANNEL
from swarm_runtime import codec
from swarm_runtime.config import FaultConfig, RunConfig
from swarm_runtime.wire_spec import WireSpec
from test_record_robustness import ROBOTS, STEPS, _episode_arrays

WIRE = WireSpec.default()


def _episode(active=None) -> dict:
    """The shared hand-built episode arrays, with ``active`` [T, N] if given."""
    arrays = _episode_arrays(0)
    if active is not None:
        arrays["active"] = active
    return arrays


def _record(tmp_path, *, clock="lockstep", absent=(), server=None, robots=None, preds=(), active=None,
            stream_tail=b""):
    """preds: (key_sender, sender, episode, step, z_value, active_bit) entries of the stream."""
    run_dir = tmp_path / "run"
    cfg = RunConfig(robots=ROBOTS, faults="clean", fault=FaultConfig.preset("clean"), episodes=1, steps=STEPS,
                    run_id="round3", clock=clock, absent=absent)
    (run_dir / "episodes").mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    np.savez(run_dir / "episodes" / "episode_000.npz", **_episode(active))
    rh = codec.run_hash(cfg.run_id)
    with open(run_dir / "predictions.msgpack", "wb") as fh:
        for key_sender, sender, episode, step, z, bit in preds:
            obs = np.zeros(WIRE.obs_width, np.float32)
            obs[ACTIVE_CHANNEL] = bit
            payload = codec.encode_prediction(rh, sender, episode, step, np.full(WIRE.z_shape, z, np.float32),
                                              obs, [], [], np.zeros(WIRE.memory_width, np.float32), spec=WIRE)
            fh.write(msgpack.packb([key_sender, payload], use_bin_type=True))
        fh.write(stream_tail)
    (run_dir / "robots").mkdir()
    for i in range(ROBOTS):
        data = {"robot": i, "sent": STEPS, "model_steps": STEPS, "wait_timeouts": 0}
        data.update((robots or {}).get(i, {}))
        (run_dir / "robots" / f"{i}.json").write_text(json.dumps(data))
    srv = {"episodes_done": [0], "missing_commands": 0, "expected_commands": ROBOTS * STEPS, "deaths": {},
           "never_started": [], "aborted": "", "late_commands": 0,
           "real_time_factor": 2.0, "real_time_factor_with_resets": 1.5}
    srv.update(server or {})
    (run_dir / "server.json").write_text(json.dumps(srv))
    return run_dir


def _summary(run_dir):
    from swarm_runtime.record import load_record
    from swarm_runtime.stats import summarize

    return summarize(load_record(run_dir))


def test_memory_latency_percentiles_are_in_ms(tmp_path):
    # p99 computed as p90, or us -> s instead of us -> ms.
    lat = {0: list(range(1000, 101000, 1000)), 1: [500, 2500], 2: []}
    s = _summary(_record(tmp_path, robots={i: {"latency_us": v} for i, v in lat.items()}))
    every = np.array(lat[0] + lat[1], dtype=np.float64) / 1000.0
    assert s["memory_latency_ms"] == {"p50": pytest.approx(np.percentile(every, 50)),
                                      "p99": pytest.approx(np.percentile(every, 99)), "samples": 102}
    assert s["memory_latency_ms"]["p99"] > 98.0  # ms: the largest sample is 100 ms


@pytest.mark.parametrize("server, robots, clock, absent, repeatable", [
    ({}, {}, "lockstep", (), True),
    ({"missing_commands": 1}, {}, "lockstep", (), False),
    ({}, {1: {"wait_timeouts": 2}}, "lockstep", (), False),
    ({"never_started": [2]}, {}, "lockstep", (2,), True),  # --absent is chosen, not timed
    ({"never_started": [2]}, {}, "lockstep", (), False),
    ({"deaths": {"1": {"episode": 0, "step": 2}}}, {}, "lockstep", (), False),
    ({"aborted": "no live robots"}, {}, "lockstep", (), False),
    ({"episodes_done": []}, {}, "lockstep", (), False),  # cut short (Ctrl-C, a dead server): where is timing
    ({"late_starts": {"2": {"episode": 0, "step": 3}}}, {}, "lockstep", (), False),
    ({}, {}, "realtime", (), False),
])
def test_repeatable_flag_follows_every_condition(tmp_path, server, robots, clock, absent, repeatable):
    assert _summary(_record(tmp_path, server=server, robots=robots, clock=clock, absent=absent))["repeatable"] is repeatable


def test_a_robot_that_came_up_after_the_start_up_timeout_is_reported(tmp_path):
    from swarm_runtime.stats import format_summary

    s = _summary(_record(tmp_path, server={"late_starts": {"2": {"episode": 0, "step": 3}}}))
    assert s["late_starts"] == {"2": {"episode": 0, "step": 3}}
    assert "came up after the start-up timeout (inactive until the next episode)" in format_summary(s)


def test_summary_timing_fields_come_from_the_right_counters(tmp_path):
    s = _summary(_record(tmp_path, clock="realtime",
                         server={"expected_commands": 40, "missing_commands": 4, "late_commands": 1}))
    assert s["late_command_share"] == pytest.approx(0.1)  # missing / expected, not late / expected
    assert s["real_time_factor"] == 2.0  # the stepping loops' factor, not the one with resets
    assert s["commands"] == {"expected": 40, "missing": 4, "late": 1}


def test_prediction_dispersion_leaves_out_inactive_robots(tmp_path):
    # robot 2 is inactive (obs[ACTIVE_CHANNEL] = 0) and predicts something else; the active ones agree.
    preds = [(i, i, 0, t, 5.0 if i == 2 else 1.0, 0.0 if i == 2 else 1.0) for i in range(ROBOTS) for t in range(STEPS)]
    s = _summary(_record(tmp_path, preds=preds))
    assert s["episodes"][0]["prediction_dispersion"] == 0.0


def test_predictions_outside_the_run_are_rejected_not_a_crash(tmp_path):
    # step == T (or episode == E) must be counted as rejected, not index the arrays.
    from swarm_runtime.record import load_record

    preds = [(0, 0, 0, 0, 1.0, 1.0), (1, 1, 0, STEPS, 1.0, 1.0), (2, 2, 1, 0, 1.0, 1.0), (1, 0, 0, 1, 1.0, 1.0)]
    rec = load_record(_record(tmp_path, preds=preds))
    assert rec.pred_rejected == 3  # two out of range, one under another robot's key
    assert rec.predicted[0].sum() == 1 and rec.predicted[0, 0, 0]


def test_a_garbage_tail_keeps_the_complete_predictions(tmp_path):
    # a tail that is not msgpack at all (0xc1 is never used) ended load_record with an error.
    from swarm_runtime.record import iter_stream, load_record

    run_dir = _record(tmp_path, preds=[(0, 0, 0, 0, 1.0, 1.0), (1, 1, 0, 1, 1.0, 1.0)], stream_tail=b"\xc1\xc1garbage")
    assert len(list(iter_stream(run_dir / "predictions.msgpack"))) == 2
    assert load_record(run_dir).predicted[0].sum() == 2

def test_trajectory_plot_draws_each_robots_path(tmp_path, monkeypatch):
    # a dead robot's path ends where it died and is dashed; x is x and y is y.
    import matplotlib.pyplot as plt

    from swarm_runtime.replay import plot_record

    active = np.ones((STEPS + 1, ROBOTS), bool)
    active[2:, 1] = False  # robot 1 dies after frame 1
    run_dir = _record(tmp_path, active=active)
    figures = []
    monkeypatch.setattr(plt, "close", lambda fig: figures.append(fig))
    plot_record(run_dir, tmp_path / "plot.png")
    pos = _episode(active)["positions"] * 10.0  # drawn in metres: a 10 m arena
    lines = figures[0].axes[0].get_lines()
    assert len(lines) == 3 * ROBOTS
    for i in range(ROBOTS):
        path, start, end = lines[3 * i: 3 * i + 3]
        last = 2 if i == 1 else STEPS + 1
        np.testing.assert_allclose(path.get_xdata(), pos[:last, i, 0])
        np.testing.assert_allclose(path.get_ydata(), pos[:last, i, 1])
        assert path.get_linestyle() == ("--" if i == 1 else "-")
        np.testing.assert_allclose([end.get_xdata()[0], end.get_ydata()[0]], pos[last - 1, i])
        np.testing.assert_allclose([start.get_xdata()[0], start.get_ydata()[0]], pos[0, i])

def test_progress_line_text():
    # the 1-based episode and sim-time / wall-time speed are checked.
    from swarm_runtime.run_monitor import progress_line

    cfg = RunConfig(robots=5, episodes=2, steps=20)
    msg = {"kind": "step", "episode": 0, "step": 10, "utility": 0.5, "alive": 4, "wall_s": 0.5}
    assert progress_line(msg, cfg) == "episode 1/2  step 10/20  utility +0.500  alive 4/5  speed 2.00x"
    assert progress_line({"kind": "wait", "alive": 3}, cfg) == "waiting for robots: 3/5 alive"


@pytest.mark.parametrize("raw", ['{"kind": "step", "episode": Infinity, "step": 1, "utility": 0, "alive": 1, "wall_s": 1}',
                                 '{"kind": "step", "episode": 1e400, "step": 1, "utility": 0, "alive": 1, "wall_s": 1}',
                                 '{"kind": "step", "episode": 0, "step": 1, "utility": "x", "alive": 1, "wall_s": 1}',
                                 '{"kind": "wait", "alive": true}', '{"kind": "wait", "alive": 2.5}'])
def test_a_progress_message_with_wrong_field_types_is_refused_as_documented(raw):
    # Anyone on the bus can publish there: only ValueError / TypeError / KeyError may come out (the
    # launcher's callback counts those; int(inf) raised OverflowError, which escaped it).
    from swarm_runtime.run_monitor import progress_line

    with pytest.raises((ValueError, TypeError, KeyError)):
        progress_line(json.loads(raw), RunConfig(robots=5))


def test_robot_stats_file_holds_link_counters_and_latencies(tmp_path):
    # the per-link counters and latency samples a robot writes at exit.
    from agents.agent import Agent
    from swarm_runtime.robot import RobotNode

    cfg = RunConfig(robots=3, faults="clean", fault=FaultConfig.preset("clean"), steps=5, run_id="stats")
    node = RobotNode(0, cfg, port=0, agent=Agent(seed=0), out_dir=tmp_path)
    node._start_episode(0)
    node.intake.listen([], [1, 2], -1)
    h = np.ones(WIRE.memory_width, np.float32)
    node.intake.file(codec.encode_memory(node.rh, 1, 0, 0, time.time_ns() - 3_000_000, h, spec=WIRE), 1)  # 3 ms ago
    node.intake.file(codec.encode_memory(node.rh, 2, 0, 1, time.time_ns(), h, spec=WIRE), 2)
    node._write_stats()
    stats = json.loads((tmp_path / "robots" / "0.json").read_text())
    assert stats["links"]["1"]["received"] == 1 and stats["links"]["1"]["delivered"] == 1
    assert stats["links"]["2"]["received"] == 1
    assert len(stats["latency_us"]) == 2 and 3000 <= stats["latency_us"][0] < 1_000_000


_FINISH_ONCE_STDOUT_CLOSED = """
import select, sys
from pathlib import Path
from swarm_runtime.run_cli import _finish
poller = select.poll()
poller.register(sys.stdout.fileno(), select.POLLOUT)
while not any(events & select.POLLERR for _, events in poller.poll(100)):
    pass  # wait until the reader is gone, so the summary's print must fail
sys.exit(_finish(Path(sys.argv[1]), int(sys.argv[2])))
"""


@pytest.mark.parametrize("run_code, expected", [(0, 141), (1, 1)])
def test_a_closed_stdout_ends_the_summary_quietly_after_the_record_is_written(tmp_path, run_code, expected):
    import subprocess
    import sys

    run_dir = _record(tmp_path)
    proc = subprocess.Popen([sys.executable, "-c", _FINISH_ONCE_STDOUT_CLOSED, str(run_dir), str(run_code)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()  # `swarm-run ... | head` after head has exited
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == expected, err
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert json.loads((run_dir / "summary.json").read_text())["messages"]["rejected"] == 0


def test_a_json_write_cut_short_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    import os

    from swarm_common.atomic import atomic_write_json

    path = tmp_path / "summary.json"
    atomic_write_json(path, {"old": 1})

    def full_disk(fd):  # the text has landed in the temporary; flushing it to disk fails
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(OSError):
        atomic_write_json(path, {"new": 2, "padding": "x" * 100})
    monkeypatch.undo()
    assert json.loads(path.read_text()) == {"old": 1} and sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_a_summary_that_cannot_be_written_is_one_error_line_and_still_printed(tmp_path, monkeypatch, capsys):
    from swarm_runtime import run_cli
    from swarm_runtime.run_cli import _finish

    run_dir = _record(tmp_path)

    def full_disk(path, data, indent=None):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(run_cli, "atomic_write_json", full_disk)
    assert _finish(run_dir, 0) == 1
    out, err = capsys.readouterr()
    assert "1 episode(s) completed" in out
    assert err.strip().splitlines() == [f"swarm-run: error: cannot write {run_dir / 'summary.json'}: "
                                        "[Errno 28] No space left on device"]
