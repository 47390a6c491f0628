"""One robot process: sense (state/<me>), remember (mem/*), predict (pred/<me>), act (cmd/<me>).

``RobotNode`` runs in a process forked by the launcher (``robot_process.run_robot``) after it built
the agent and before any Zenoh session existed; it opens its own client session, declares its
liveliness token and then reacts to the server's state messages, one per 0.1 s model step (the
40 Hz position / velocity PID runs inside the physics server, which holds this robot's command for
the step):

- its controller (``--controller``; by default the nominal flocking law on the locally sensed
  neighbour offsets) -> acceleration command, published first (a controller reads the state
  only, so the server's physics overlaps the agent step);
- unless the fault model skips this step: the mean of the newest memory held from each current
  live neighbour (fault filtered at this receiver; zero if none), one agent step (batch 1, h
  carried continuously from 0 at episode start), publish the memory and the prediction.

A planning controller (``controllers.PlannedFlocking``) replans at steps 0, R, 2R, ... on the memory
of that step's agent step: there the order is agent step, memory, plan choice (one batch-P call),
command, prediction; its choice and scores are appended to ``robots/<me>.plans.msgpack``. Between
replans, and at a replanning step the robot skips, the held plan's command goes out first as above.

In lockstep the robot first waits (up to the step deadline) until it holds every memory the fault
model says is delivered by now, so runs are repeatable. It exits when the server says stop, when the
server's liveliness token goes away, or when the server has been silent for longer than it ever
waits (``RunConfig.server_silence_limit_s``). The
main thread blocks on its event queue of typed events (``robot_events``; no polling loop beyond a
0.5 s silence check); memories are filed by the Zenoh callback thread (``memory_intake.MemoryIntake``)
and wake the main thread only while it waits for one. Every vector is sized by the run's
``WireSpec`` (``RunConfig.wire``), which the agent must match.
"""

from __future__ import annotations

import collections
import functools
import json
import os
import queue
import time
from pathlib import Path

import numpy as np

from physics_server.observation import ACTIVE_CHANNEL
from swarm_common.atomic import atomic_write_json
from swarm_runtime import codec
from swarm_runtime.bus import Keys, closing, declare_data_publisher, key_index, open_client
from swarm_runtime.config import RunConfig
from swarm_runtime.controllers import CONTROLLERS, PlannedFlocking
from swarm_runtime.decision_log import DecisionLog
from swarm_runtime.faults import FaultModel
from swarm_runtime.lifeline import ignore_stop_signals
from swarm_runtime.memory_intake import MemoryIntake
from swarm_runtime.robot_events import (MEMORY_FILED, ControlReceived, MemoryFiled, NewEpisodeState,
                                        RobotEvent, RobotToken, ServerToken, StateReceived, ThinkLater)
from swarm_runtime.state_intake import StateIntake
from swarm_runtime.wire_spec import WireSpec

class _Stop(Exception):
    """Leave the robot loop."""


class RobotNode:
    """State of one robot process across episodes (see module docstring)."""

    def __init__(self, me: int, cfg: RunConfig, port: int, agent, out_dir: Path, planner=None):
        """``planner``: a ``planner_models.RunPlanner`` for a planning controller (its agent is ``agent``)."""
        import torch

        self.torch = torch
        self.me, self.cfg, self.port, self.agent = me, cfg, port, agent
        self.wire = cfg.wire
        mismatches = self.wire.mismatches(WireSpec.from_agent_config(agent.cfg))
        if mismatches:  # swarm-run refuses such an agent before any process starts
            raise ValueError(f"robot {me}: the agent does not fit the run's wire spec ({', '.join(mismatches)})")
        self.out_dir = out_dir
        self.keys = Keys(cfg.run_id)
        if planner is not None:
            self.controller = PlannedFlocking(planner.planner, planner.grid, planner.replan_every)
        else:
            self.controller = CONTROLLERS[cfg.controller]()  # a name RunConfig has validated
        self.planned = planner is not None
        self.decisions = DecisionLog(out_dir, me)  # robots/<me>.plans.msgpack
        self.rh = codec.run_hash(cfg.run_id)
        # SimpleQueue (C) rather than Queue (Python locks and a Condition): ~4 hand-offs per model step.
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        # Events a lockstep wait set aside (see _wait_for_expected): older than anything still in
        # ``events``, so the main loop takes them first and a stop never overtakes a step.
        self.backlog: collections.deque[RobotEvent] = collections.deque()
        self.took_last_state = False  # the state of the run's last step has been acted on
        self.alive: set[int] = set(range(cfg.robots))
        self.subscribers: dict[int, object] = {}
        self._listened: tuple[int, ...] | None = None  # the listen set last subscribed to
        # Shared with the Zenoh callback thread, which files memories into it (own lock).
        self.intake = MemoryIntake(me, cfg)
        self.state_intake = StateIntake(me, cfg, self.intake.reject)  # main thread only
        self.episode = -1  # the episode the main thread is in
        self.faults: FaultModel | None = None
        self.h = torch.zeros(1, 1, self.wire.memory_width)  # [B=1, N=1, memory_width]
        # Preallocated agent inputs, refilled in place every step (no per-step tensor allocation).
        self.obs_t = torch.zeros(1, 1, self.wire.obs_width)  # [1, 1, obs_width]
        self.nbar_t = torch.zeros(1, 1, self.wire.memory_width)  # [1, 1, memory_width]
        self.obs_np = self.obs_t.view(-1).numpy()  # [obs_width] view of obs_t
        self.nbar_np = self.nbar_t.view(-1).numpy()  # [memory_width] view of nbar_t
        self.sent = 0
        self.wait_timeouts = 0
        self.model_steps = 0
        self.skipped = 0
        self.last_server = time.monotonic()
        self.heard_server = False
        self.server_seen = False
        self._handlers = {StateReceived: self._on_state_received, ThinkLater: self._on_think_later,
                          NewEpisodeState: self._on_new_episode_state, MemoryFiled: self._on_memory_filed,
                          ControlReceived: self._on_control_received, RobotToken: self._on_robot_token,
                          ServerToken: self._on_server_token}

    # ----- callbacks (Zenoh threads): memories are filed here, the rest goes to the main thread -----
    def _on_state(self, sample) -> None:
        self.events.put(StateReceived(sample.payload.to_bytes()))

    def _on_mem(self, sender: int, sample) -> None:
        """Memory callback of the subscription to ``mem/<sender>`` (bound per sender, so the key
        need not be parsed: a subscription to one exact key only ever delivers that key)."""
        if self.intake.file(sample.payload.to_bytes(), sender):
            self.events.put(MEMORY_FILED)

    def _on_control(self, sample) -> None:
        self.events.put(ControlReceived(sample.payload.to_bytes()))

    def _on_robot_alive(self, sample) -> None:
        self.events.put(RobotToken(key_index(sample.key_expr), str(sample.kind).endswith("DELETE")))

    def _on_server_alive(self, sample) -> None:
        self.events.put(ServerToken(str(sample.kind).endswith("DELETE")))

    # ----- main loop -----
    def run(self) -> None:
        """Open the session, declare everything, serve until stopped; always close the session."""
        session = open_client(self.port)
        with closing(session):
            self.session = session
            self.pub_mem = declare_data_publisher(session, self.keys.mem(self.me))
            self.pub_cmd = declare_data_publisher(session, self.keys.cmd(self.me))
            self.pub_pred = declare_data_publisher(session, self.keys.pred(self.me))
            decls = [
                session.declare_subscriber(self.keys.state(self.me), self._on_state),
                session.declare_subscriber(self.keys.control(), self._on_control),
                session.liveliness().declare_subscriber(self.keys.all_robots_alive(), self._on_robot_alive),
                session.liveliness().declare_subscriber(self.keys.server_alive(), self._on_server_alive,
                                                        history=True),
            ]
            self._warm_up()
            token = session.liveliness().declare_token(self.keys.robot_alive(self.me))
            try:
                self._loop()
            except _Stop:
                pass
            finally:
                ignore_stop_signals()  # a second stop signal must not cut the stats file short
                self.decisions.close()
                self._write_stats()
                token.undeclare()
                for d in decls + list(self.subscribers.values()):
                    d.undeclare()

    def _warm_up(self) -> None:
        """One throw-away agent step and control call: first calls are slow (lazy init, page faults)."""
        with self.torch.inference_mode():
            h = self.agent.step(self.obs_t, self.nbar_t, self.h)  # [1, 1, memory_width]
            self.agent.predict_collective(h)
        if self.planned:
            self.controller.plan(h)
            self.controller.start_episode()
            self.controller.plan_ms.clear()  # the warm-up's choice is no replan
        empty = np.zeros((0, codec.PLANAR), dtype=np.float32)
        self.controller.command(codec.State(self.me, 0, 0, np.ones(self.wire.obs_width, dtype=np.float32), (),
                                            empty, empty, empty, (), False))

    def _loop(self) -> None:
        startup_deadline = time.monotonic() + self.cfg.startup_timeout_s + 10.0
        while True:
            if self.backlog:
                event = self.backlog.popleft()
            else:
                try:
                    event = self.events.get(timeout=0.5)
                except queue.Empty:
                    event = None
            if event is not None:
                self._handle(event)
                continue  # silence is judged on an empty queue: after a stall it may hold the next state
            now = time.monotonic()
            if self.heard_server and now - self.last_server > self.cfg.server_silence_limit_s:
                raise _Stop
            if not self.heard_server and now > startup_deadline:
                raise _Stop

    def _handle(self, event: RobotEvent) -> None:
        self._handlers[type(event)](event)

    def _on_state_received(self, event: StateReceived) -> None:
        st = self._decode_state(event.payload)
        if st is not None:
            self._take_state(st)

    def _on_think_later(self, event: ThinkLater) -> None:  # a state acted on early (_wait_for_expected)
        self._think(event.state)

    def _on_new_episode_state(self, event: NewEpisodeState) -> None:  # decoded while a step waited
        self._take_state(event.state)

    def _on_memory_filed(self, event: MemoryFiled) -> None:  # arrived while waiting (already filed)
        pass

    def _on_control_received(self, event: ControlReceived) -> None:
        self.last_server, self.heard_server = time.monotonic(), True
        try:
            ctl = json.loads(event.payload)
        except ValueError:
            self.intake.reject("not_msgpack")
            return
        if isinstance(ctl, dict) and ctl.get("run") == self.cfg.run_id and ctl.get("kind") == "stop":
            raise _Stop

    def _on_robot_token(self, event: RobotToken) -> None:
        if event.robot is None or not 0 <= event.robot < self.cfg.robots:  # not a robot of this run
            self.intake.reject("unknown_robot_token")
        elif event.gone:
            # After the run's last state a neighbour leaves because the server said stop (which
            # follows this robot's own last command), having sent every memory it owed: it still
            # counts for the last step, or whether it left first would be timing, not seed.
            if not self.took_last_state:
                self.alive.discard(event.robot)
        else:
            self.alive.add(event.robot)

    def _on_server_token(self, event: ServerToken) -> None:
        if event.gone:
            if self.server_seen:
                raise _Stop
        else:
            self.server_seen = True

    def _start_episode(self, episode: int) -> None:
        self.episode = episode
        self.faults = FaultModel(self.cfg.fault, self.cfg.seed, episode, self.cfg.steps, self.cfg.ticks_per_step)
        self.h = self.torch.zeros(1, 1, self.wire.memory_width)  # [1, 1, memory_width]: GRU restarts from zero
        if self.planned:
            self.controller.start_episode()
        self.intake.start_episode(episode, self.faults, self.subscribers)  # subscribed before it started

    def _subscribe(self, listen, step: int) -> None:
        """Subscribe to new memory senders. One made on the pre-episode round (step -1) is in place
        before anyone sends (the server starts step 0 after every robot answered step -1); one made
        later, at model step s, ignores messages of steps <= s (they may or may not have raced in).
        The inbox learns of a subscription before it exists (callbacks may fire at once); Zenoh
        declare / undeclare run without the lock (a callback in flight may be waiting for it)."""
        if step >= 0 and listen == self._listened:  # the usual case: nothing new to subscribe to
            return
        self._listened = listen
        # New episode, new graph: drop the senders nobody asked us to listen to.
        dropped = [j for j in self.subscribers if j not in listen] if step < 0 else []
        new = [j for j in listen if j != self.me and j not in self.subscribers]
        self.intake.listen(dropped, new, step)
        for j in dropped:
            self.subscribers.pop(j).undeclare()
        for j in new:
            self.subscribers[j] = self.session.declare_subscriber(self.keys.mem(j), functools.partial(self._on_mem, j))

    def _take_state(self, st: codec.State) -> None:
        if st.episode != self.episode:
            self._start_episode(st.episode)
        self._act(st)
        self._think(st)

    def _decode_state(self, payload: bytes) -> codec.State | None:
        """Validated state addressed to this robot, or None (rejected and counted)."""
        st = self.state_intake.admit(payload, self.episode)
        if st is not None:
            self.last_server, self.heard_server = time.monotonic(), True
        return st

    def _act(self, st: codec.State) -> None:
        """Subscriptions and the command of one state (step -1: acknowledge the subscriptions)."""
        self._subscribe(st.listen, st.step)
        if st.episode == self.cfg.episodes - 1 and st.step == self.cfg.steps - 1:
            self.took_last_state = True
        if st.step < 0:
            self.pub_cmd.put(codec.encode_command(self.rh, self.me, st.episode, st.step,
                                                  np.zeros(codec.PLANAR, dtype=np.float32), False))
            return
        if self._plans_at(st):
            return  # the command follows this step's plan choice (_model_step)
        # A controller reads the state only, so the command goes out first and the server's physics
        # overlaps this robot's agent step (pipelining; results are unchanged).
        self._command(st)

    def _command(self, st: codec.State) -> None:
        acc = self.controller.command(st)
        self.pub_cmd.put(codec.encode_command(self.rh, self.me, st.episode, st.step, acc,
                                              not self.faults.skips(self.me, st.step)))

    def _plans_at(self, st: codec.State) -> bool:
        """Whether this step's command waits for a plan choice: a planning controller's replanning
        step that the robot does not skip (a skipped step has no new memory: the held plan flies)."""
        return self.planned and self.controller.replans_at(st.step) and not self.faults.skips(self.me, st.step)

    def _plan(self, st: codec.State) -> None:
        """Choose this step's plan on the new memory, send the command, log the decision."""
        index, scores = self.controller.plan(self.h)
        self._command(st)
        self.decisions.write(st.episode, st.step, index, scores)

    def _think(self, st: codec.State) -> None:
        """The agent step of one state (after ``_act``), unless skipped."""
        if st.step < 0 or st.step >= self.cfg.steps:
            return
        self.intake.current_step = st.step
        if self.faults.skips(self.me, st.step):
            self.skipped += 1
        else:
            self._model_step(st, st.step)

    def _model_step(self, st: codec.State, step: int) -> None:
        torch = self.torch
        if self.cfg.clock == "lockstep":
            self._wait_for_expected(st.neighbors, step)
        nbar, used = self.intake.neighbor_mean(st.neighbors, self.alive, step)  # [memory_width]
        np.copyto(self.obs_np, st.obs)  # into obs_t [1, 1, obs_width]
        np.copyto(self.nbar_np, nbar)  # into nbar_t [1, 1, memory_width]
        with torch.inference_mode():
            self.h = self.agent.step(self.obs_t, self.nbar_t, self.h)  # [1, 1, memory_width]
            z_hat = self.agent.predict_collective(self.h)  # [1, 1, horizons, tokens, token_width]
        h_np = self.h.view(-1).numpy()  # [memory_width]
        self.model_steps += 1
        if st.obs[ACTIVE_CHANNEL] > 0.5:  # an inactive robot neither sends nor keeps memory
            self.pub_mem.put(codec.encode_memory(self.rh, self.me, st.episode, step, time.time_ns(), h_np,
                                                 spec=self.wire))
            self.sent += 1
        if self._plans_at(st):  # after the memory went out: neighbours need not wait for the choice
            self._plan(st)
        self.pub_pred.put(codec.encode_prediction(self.rh, self.me, st.episode, step, z_hat.numpy(),
                                                  st.obs, st.neighbors, used, h_np, spec=self.wire))

    def _wait_for_expected(self, neighbors, step: int) -> None:
        """Lockstep: process memories until every expected one is held or the deadline passes.

        A state of the next step that arrives meanwhile is acted on at once (its command does not
        depend on the agent, so the server need not wait for this robot's memory chain); its agent
        step goes to the backlog, behind this one. The server's stop (or its goodbye) goes to the
        backlog too: it comes right after the last commands, and the steps already begun must still
        be recorded. The main loop empties the backlog, in order, before it takes new events."""
        deadline = time.monotonic() + self.cfg.step_deadline_s
        while self.intake.still_missing(neighbors, self.alive, step):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.wait_timeouts += 1
                break
            try:
                event = self.events.get(timeout=remaining)
            except queue.Empty:
                continue
            if isinstance(event, StateReceived):
                st = self._decode_state(event.payload)
                if st is not None and st.episode == self.episode and st.step >= 0:
                    self._act(st)
                    self.backlog.append(ThinkLater(st))
                elif st is not None:  # a new episode: everything of it waits for this step
                    self.backlog.append(NewEpisodeState(st))
            elif isinstance(event, (ControlReceived, ServerToken)):
                self.backlog.append(event)
            else:
                self._handle(event)
        self.intake.stop_waiting()

    def _write_stats(self) -> None:
        rejected, link_totals, latencies_us = self.intake.run_totals()
        lat = np.asarray(latencies_us, dtype=np.int64)
        stats = {
            "robot": self.me, "pid": os.getpid(), "sent": self.sent, "model_steps": self.model_steps,
            "states": self.state_intake.taken, "pre_episode_states": self.state_intake.pre_episode,
            # Every state of a model step ends in an agent step or a counted skip, unless the robot
            # was stopped while its agent steps lagged behind its commands (the summary reports it).
            "unfinished_steps": (self.state_intake.taken - self.state_intake.pre_episode
                                 - self.model_steps - self.skipped),
            "skipped": self.skipped, "wait_timeouts": self.wait_timeouts, "rejected": rejected,
            "links": {str(j): v for j, v in sorted(link_totals.items())},
            "latency_us": lat.tolist()[-5000:],
        }
        if self.planned:
            stats.update(self.controller.timing())
        atomic_write_json(self.out_dir / "robots" / f"{self.me}.json", stats)
