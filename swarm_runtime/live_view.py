"""`swarm-run --view` / `--view-save FILE`: the run as it happens, in Foxglove (Foxglove SDK).

The launcher hands every prediction it records to ``LiveView.take_prediction``; a worker thread
decodes them and, once a model step is complete, logs its frame on the channels of the export
(mcap_schemas.CHANNELS, messages from foxglove_messages.py) to a WebSocket server on 127.0.0.1
(the Foxglove app connects to it: no display is needed on the run's host) and / or an MCAP file.

A frame is what the robots stepped from: positions, velocities, task vectors and the active bit
from their observations (a robot that skipped the step keeps its last state), links from the
neighbours the server reported to them, quantities and utility computed from those. A model step is
complete when every robot that was started has predicted it, or once a prediction two steps later
arrives; a prediction for a step already shown is left to the record. The observation carries no
altitude: robots are drawn at the flight altitude, on the ground once inactive. The view never
breaks the run: a failure is one warning line, and the view (or the failed half of it) is off.
"""

from __future__ import annotations

import json
import logging
import queue
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

HOST = "127.0.0.1"  # loopback only: anyone who can reach the port sees the run
COMPLETE_AFTER_STEPS = 2  # a model step is shown once a prediction this many steps later arrives
SERVER_STOP_S = 5.0
_STOP = object()


@dataclass(frozen=True)
class ViewOptions:
    """serve: a WebSocket server on ``HOST``:``port`` (0: a free port); save: an MCAP file to write."""

    serve: bool = False
    port: int = 0
    save: Path | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--view-port {self.port} is not a TCP port")

    @property
    def wanted(self) -> bool:
        return self.serve or self.save is not None


def start_view(cfg, options: ViewOptions, say: Callable[[str], None]) -> "LiveView | None":
    """The live view of the run with RunConfig ``cfg`` (None if none is wanted or none could start);
    ``say`` prints one line (the WebSocket URL, a warning)."""
    if not options.wanted:
        return None
    try:
        import foxglove
    except ImportError:
        say("swarm-run: warning: no live view: the Foxglove SDK is not installed (pip install foxglove-sdk)")
        return None
    view = LiveView(cfg, foxglove.Context(), say)
    if options.serve:
        if not logging.getLogger("swarm_runtime").isEnabledFor(logging.DEBUG):
            # A viewer that leaves without closing is no concern of the run: the SDK would print it
            # on the run's stderr (through the root logger); -v leaves its lines on.
            logging.getLogger("foxglove.websocket").setLevel(logging.CRITICAL)
        try:
            view.server = foxglove.start_server(name=f"swarm-run {cfg.run_id}", host=HOST, port=options.port,
                                                context=view.context)
        except Exception as exc:  # the SDK raises RuntimeError (FoxgloveError) with the OS's reason
            say(f"swarm-run: warning: no live view on {HOST}:{options.port}: {_reason(exc)}")
        else:
            say(f"swarm-run: live view on ws://{HOST}:{view.server.port} (Foxglove: Open connection, "
                "Foxglove WebSocket)")
    if options.save is not None:
        try:
            view.writer = foxglove.open_mcap(options.save, allow_overwrite=True, context=view.context,
                                             writer_options=foxglove.mcap.MCAPWriteOptions(compression_threads=0))
        except Exception as exc:
            say(f"swarm-run: warning: no live recording to {options.save}: {_reason(exc)}")
    if view.server is None and view.writer is None:
        return None
    view.start()
    return view


class LiveView:
    """The frames of a running swarm on Foxglove channels (see the module docstring)."""

    def __init__(self, cfg, context, say: Callable[[str], None]):
        from physics_server.engine_config import EngineConfig
        from swarm_runtime import codec
        from swarm_runtime.foxglove_messages import robot_colours

        self.cfg, self.context, self.say = cfg, context, say
        self.server = self.writer = None
        self.run_hash = codec.run_hash(cfg.run_id)
        self.expected = frozenset(range(cfg.robots)) - frozenset(cfg.absent)
        self.flight_altitude_m = EngineConfig.altitude_m  # the world's default, as server_node builds it
        self.colours = robot_colours(cfg.robots)
        n = cfg.robots
        self.positions = np.zeros((n, 2), np.float32)  # [N, 2] arena sides: each robot's last known state
        self.velocities = np.zeros((n, 2), np.float32)  # [N, 2] model units
        self.task_vectors = np.zeros((n, 2), np.float32)  # [N, 2]
        self.active = np.zeros(n, bool)  # [N]: never seen counts as inactive
        self.pending: dict[tuple[int, int], dict] = {}  # (episode, step) -> {robot: Prediction}
        self.shown = (-1, cfg.steps)  # the last (episode, step) shown
        self.frames, self.episodes = 0, set()
        self.failed = False
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.worker = threading.Thread(target=self._work, name="live-view", daemon=True)
        self.channels: dict = {}

    def start(self) -> None:
        import foxglove

        from swarm_runtime.mcap_schemas import CHANNELS

        for topic, channel in CHANNELS.items():
            if topic != "/plans":  # the run publishes no plans
                schema = foxglove.Schema(name=channel.schema_name, encoding="jsonschema", data=channel.schema_bytes())
                self.channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="json",
                                                        context=self.context)
        self.worker.start()

    # ----- called by the launcher -----
    def take_prediction(self, key_robot: int | None, raw: bytes) -> None:
        """A prediction payload as the recorder received it, with the robot id of its key."""
        if not self.failed:  # a failed view keeps no backlog
            self.inbox.put((key_robot, raw))

    def close(self) -> None:
        """Show the steps still pending, finish the MCAP file (with its ``run`` metadata), stop the server."""
        from swarm_runtime.foxglove_messages import run_metadata

        self.inbox.put(_STOP)
        self.worker.join()
        if self.writer is not None:
            try:
                self.writer.write_metadata("run", run_metadata(self.cfg, episodes=len(self.episodes),
                                                               frames=self.frames))
                self.writer.close()
            except Exception as exc:
                self.say(f"swarm-run: warning: the live recording may be incomplete: {_reason(exc)}")
        if self.server is not None:
            stopping = threading.Thread(target=self._stop_server, name="live-view-stop", daemon=True)
            stopping.start()
            stopping.join(SERVER_STOP_S)  # a client stuck in its handshake must not hold up the run's end
            if stopping.is_alive():
                self.say(f"swarm-run: warning: the live view server did not stop within {SERVER_STOP_S:g} s")

    def _stop_server(self) -> None:
        """Stop the server and wait until its port is closed (stop returns before the listener goes)."""
        port = self.server.port
        self.server.stop()
        deadline = time.monotonic() + SERVER_STOP_S
        while _listening(port) and time.monotonic() < deadline:
            time.sleep(0.02)

    # ----- the worker thread -----
    def _work(self) -> None:
        while (item := self.inbox.get()) is not _STOP:
            if not self.failed:
                self._guarded(self._take, *item)
        if not self.failed:
            self._guarded(self._show_until, (self.cfg.episodes, 0))

    def _guarded(self, action, *args) -> None:
        try:
            action(*args)
        except Exception as exc:  # a view that fails must not take the run (or its record) with it
            self.failed = True
            self.say(f"swarm-run: warning: the live view stopped: {_reason(exc)}")

    def _take(self, key_robot: int | None, raw: bytes) -> None:
        from swarm_runtime import codec

        try:
            p = codec.decode_prediction(raw, self.run_hash, self.cfg.robots, spec=self.cfg.wire)
        except codec.MessageRejected:
            return  # counted when the record is read back
        at = (p.episode, p.step)
        if (key_robot != p.sender or not (0 <= p.episode < self.cfg.episodes and 0 <= p.step < self.cfg.steps)
                or at <= self.shown):
            return
        self.pending.setdefault(at, {}).setdefault(p.sender, p)  # a second one is a replay: the first stays
        if self.expected <= self.pending[at].keys():
            self._show_until(at, inclusive=True)
        back = self._index(at) - COMPLETE_AFTER_STEPS
        if back >= 0:
            self._show_until(divmod(back, self.cfg.steps), inclusive=True)

    def _index(self, at: tuple[int, int]) -> int:
        return at[0] * self.cfg.steps + at[1]

    def _show_until(self, last: tuple[int, int], inclusive: bool = False) -> None:
        """Show every pending step up to ``last``, in order."""
        for at in sorted(k for k in self.pending if k < last or (inclusive and k == last)):
            self._show(at, self.pending.pop(at))
            self.shown = at

    def _show(self, at: tuple[int, int], predictions: dict) -> None:
        from physics_server.collective import collective_state, utility
        from physics_server.observation import (ACTIVE_CHANNEL, POSITION_CHANNELS, TASK_CHANNELS,
                                                VELOCITY_CHANNELS)
        from swarm_runtime.foxglove_messages import (active_links, frame_log_time_ns, frame_messages,
                                                     predictions_message)

        episode, step = at
        n = self.cfg.robots
        predicted = np.zeros(n, bool)  # [N]
        z_hat = np.zeros((n,) + self.cfg.wire.z_shape, np.float32)  # [N, *z_shape]
        adjacency = np.zeros((n, n), bool)  # [N, N]
        neighbours, used = [[] for _ in range(n)], [[] for _ in range(n)]
        for i, p in predictions.items():
            predicted[i], z_hat[i], neighbours[i], used[i] = True, p.z_hat, list(p.neighbors), list(p.used)
            adjacency[i, neighbours[i]] = True
            self.active[i] = p.obs[ACTIVE_CHANNEL] > 0.5
            if self.active[i]:  # an inactive robot's observation is all zeros: it stays where it was
                self.positions[i], self.task_vectors[i] = p.obs[POSITION_CHANNELS], p.obs[TASK_CHANNELS]
                self.velocities[i] = p.obs[VELOCITY_CHANNELS]
            else:
                self.velocities[i] = 0.0
        quantities = collective_state(self.positions, self.velocities, self.active, self.task_vectors,
                                      self.cfg.task)  # [10]
        t_ns = frame_log_time_ns(episode, step, self.cfg.steps)
        altitude = np.where(self.active, self.flight_altitude_m, 0.0)  # [N] m
        messages = list(frame_messages(
            episode, step, t_ns, positions=self.positions, altitude_m=altitude, velocities=self.velocities,
            active=self.active, links=active_links(adjacency | adjacency.T, self.active),
            utility=float(utility(quantities)), quantities=quantities, colours=self.colours))
        messages.append(("/predictions", predictions_message(
            episode, step, t_ns, predicted=predicted, counted=predicted & self.active, z_hat=z_hat,
            neighbours=neighbours, used=used, with_z_hat=False)))
        for topic, message in messages:
            data = json.dumps(message, allow_nan=False, separators=(",", ":")).encode()
            self.channels[topic].log(data, log_time=t_ns)
        self.frames += 1
        self.episodes.add(episode)


def _listening(port: int) -> bool:
    """Whether something listens on ``HOST``:``port`` (binding it fails; no connection is made)."""
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # connections left in TIME_WAIT do not count
        try:
            probe.bind((HOST, port))
        except OSError:
            return True
    return False


def _reason(exc: BaseException) -> str:
    from swarm_common.one_line import one_line

    return one_line(str(exc).removeprefix("FoxgloveError: ") or exc)
