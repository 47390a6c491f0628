"""The launcher's watch over a started run (``RunMonitor``) and the progress line it shows."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import threading
import time

import msgpack

from physics_server.units import DT
from swarm_common.atomic import atomic_write_json
from swarm_runtime.config import RunConfig
from swarm_runtime.run_progress import RunProgress

ROBOT_EXIT_S = 6.0  # after the server is done, how long the robots get to leave on their own
# After the server or router died there are no last agent steps to finish: robots get this long,
# then SIGINT / SIGTERM / SIGKILL this far apart, so every robot is gone within 5 s.
BROKEN_RUN_EXIT_S = 1.0
PRED_QUIET_S = 0.3  # then record until no prediction arrived for this long (the last ones in flight)


def total_pss(pids: list[int]) -> dict:
    """Summed proportional set size (psutil memory_full_info().pss) of the given processes, bytes."""
    import psutil

    total, counted = 0, 0
    for pid in pids:
        with contextlib.suppress(psutil.Error):
            total += psutil.Process(pid).memory_full_info().pss
            counted += 1
    return {"bytes": total, "processes": counted}


class RunMonitor:
    """The launcher's watch over a started run: it records every prediction into
    predictions.msgpack (and hands it to the live view, live_view.py), shows the progress
    (``RunProgress``), times the robots' start-up (launch.json) and stops the server when the router
    dies. ``run`` returns whether the router died first."""

    def __init__(self, launcher, server: subprocess.Popen, router: subprocess.Popen, robots: list,
                 t_fork: float, fork_s: float):
        from swarm_runtime import codec
        from swarm_runtime.bus import Keys, key_index

        self.max_prediction_bytes, self.key_index = codec.MAX_BYTES["pred"], key_index  # (per-message use)
        self.launcher, self.cfg, self.run_dir = launcher, launcher.cfg, launcher.run_dir
        self.server, self.router, self.robots, self.t_fork = server, router, robots, t_fork
        self.keys = Keys(self.cfg.run_id)
        self.stream = open(self.run_dir / "predictions.msgpack", "ab")
        self.stream_lock = threading.Lock()
        self.last_prediction_at = time.monotonic()
        self.progress_line = "starting"
        self.progress_done = 0  # model steps stepped, over every episode
        self.progress = RunProgress(self.cfg.episodes * self.cfg.steps, enabled=not launcher.quiet)
        self.rejected_progress = 0  # progress messages that were not the server's
        self.rejected_predictions = 0  # oversized payloads on a prediction key
        self.expected_robots = self.cfg.robots - len(self.cfg.absent)
        self.robot_tokens_seen: set[str] = set()
        self.launch = {"fork_s": fork_s, "all_alive_s": None, "since_launch_s": None}

    # ----- Zenoh callbacks -----
    def record_prediction(self, sample) -> None:
        raw = sample.payload.to_bytes()
        # Decoding is left to load_record; only what could break the stream is refused here.
        if len(raw) > self.max_prediction_bytes:
            self.rejected_predictions += 1
            return
        key_robot = self.key_index(sample.key_expr)
        entry = msgpack.packb([key_robot, raw], use_bin_type=True)
        with self.stream_lock:
            self.stream.write(entry)
            self.last_prediction_at = time.monotonic()
        if self.launcher.view is not None:
            self.launcher.view.take_prediction(key_robot, raw)

    def take_progress(self, sample) -> None:
        try:
            message = json.loads(sample.payload.to_bytes())
            self.progress_line = progress_line(message, self.cfg)
            if message["kind"] == "step":  # progress_line checked its fields
                self.progress_done = message["episode"] * self.cfg.steps + message["step"]
        except (ValueError, TypeError, KeyError, RecursionError):  # not our server's progress message
            self.rejected_progress += 1

    def time_robot_start_up(self, sample) -> None:
        self.robot_tokens_seen.add(str(sample.key_expr))
        if len(self.robot_tokens_seen) == self.expected_robots and self.launch["all_alive_s"] is None:
            self.launch["all_alive_s"] = time.monotonic() - self.t_fork  # from the first fork
            self.launch["since_launch_s"] = time.monotonic() - self.launcher.t_launch  # from swarm-run start

    # ----- the watch -----
    def router_died(self) -> bool:
        return self.router.poll() is not None

    def run(self) -> bool:
        from swarm_runtime.bus import closing, open_client
        from swarm_runtime.bus_auth import RECORDER, run_credentials

        credentials = run_credentials(self.run_dir, RECORDER) if self.cfg.bus_auth else None
        try:
            session = open_client(self.cfg.port, give_up=self.router_died, credentials=credentials)
        except ConnectionError:
            if not self.router_died():
                raise
            self.stream.close()  # the router died before the recorder could connect
            self.launcher.broken = True
            self._write_launch()
            return True
        with closing(session):
            subs = [session.declare_subscriber(self.keys.pred("*"), self.record_prediction),
                    session.declare_subscriber(self.keys.progress(), self.take_progress),
                    session.liveliness().declare_subscriber(self.keys.all_robots_alive(), self.time_robot_start_up,
                                                            history=True)]
            token = session.liveliness().declare_token(self.keys.recorder_alive())
            router_died = self._watch_until_the_server_is_done()
            self._write_launch()
            self.launcher.broken = router_died or self.server.returncode != 0
            self._record_until_the_robots_have_left()
            token.undeclare()
            for s in subs:
                s.undeclare()
        with self.stream_lock:
            self.stream.close()
        self.launch["recorder_rejected"] = {"progress": self.rejected_progress,
                                            "oversized_prediction": self.rejected_predictions}
        self._write_launch()
        self.progress.show(self.progress_done, self.progress_line)  # where the run ended, not 1 s before
        self.progress.close()
        return router_died

    def _watch_until_the_server_is_done(self) -> bool:
        """Poll the server every 0.1 s, showing progress every 1 s; returns whether the router died
        (the bus is gone, so the server cannot finish: it is stopped)."""
        last_redraw = 0.0
        while self.server.poll() is None:
            time.sleep(0.1)
            if self.router_died():
                self._stop_the_server()
                return True
            if self.launch["all_alive_s"] is not None and "pss" not in self.launch and self.launcher.measure_memory:
                self.launch["pss"] = total_pss([p.pid for p in self.launcher.procs] + [os.getpid()])
            if time.monotonic() - last_redraw > 1.0:
                self.progress.show(self.progress_done, self.progress_line)
                last_redraw = time.monotonic()
        return False

    def _stop_the_server(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.server.pid, signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.server.wait(5.0)

    def _record_until_the_robots_have_left(self) -> None:
        """The server stops right after the last commands; each robot still finishes the agent steps
        it began and publishes their predictions before it leaves. Keep recording until every robot
        has gone and the bus has been quiet for a moment (briefly after a broken run)."""
        server_done = time.monotonic()
        exit_s = BROKEN_RUN_EXIT_S if self.launcher.broken else ROBOT_EXIT_S
        for p in self.robots:
            p.join(max(0.1, exit_s - (time.monotonic() - server_done)))
        while (time.monotonic() - self.last_prediction_at < PRED_QUIET_S
               and time.monotonic() - server_done < exit_s + 2.0):
            time.sleep(0.05)

    def _write_launch(self) -> None:
        atomic_write_json(self.run_dir / "launch.json", self.launch)


def progress_line(p: object, cfg: RunConfig) -> str:
    """The progress line for a server progress message; ValueError / TypeError / KeyError if the
    message is not one (anyone on the bus can publish on the progress key)."""
    if not isinstance(p, dict):
        raise TypeError("not a dict")
    if p["kind"] == "step":
        episode, step, alive = (_count_field(p, k) for k in ("episode", "step", "alive"))
        utility, wall_s = (_number_field(p, k) for k in ("utility", "wall_s"))
        return (f"episode {episode + 1}/{cfg.episodes}  step {step}/{cfg.steps}  "
                f"utility {utility:+.3f}  alive {alive}/{cfg.robots}  "
                f"speed {step * DT / max(wall_s, 1e-9):.2f}x")
    if p["kind"] == "wait":
        return f"waiting for robots: {_count_field(p, 'alive')}/{cfg.robots} alive"
    raise ValueError(f"unknown progress kind {p['kind']!r}")


def _count_field(p: dict, key: str) -> int:
    """An integer field of a progress message (JSON numbers such as 1e400 or Infinity are not)."""
    value = p[key]
    if not isinstance(value, int) or isinstance(value, bool):
        raise TypeError(f"{key} is not an integer")
    return value


def _number_field(p: dict, key: str) -> float:
    """A number field of a progress message (NaN prints as nan: only the line shows it)."""
    value = p[key]
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise TypeError(f"{key} is not a number")
    return float(value)
