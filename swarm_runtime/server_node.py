"""The physics-server process on the bus: drives ``physics_server.server.SwarmEngine``.

One bus round trip per 0.1 s model step: at each model-step boundary it publishes ``state/<robot>``
(own observation, current neighbours, their locally sensed offsets, nearby robots for separation,
memories to listen to), collects one ``cmd/<robot>`` per live robot (a normalised planar
acceleration, held for the step's control ticks: the engine anchors the velocity set-point at the
boundary, and the 40 Hz position/velocity PID runs inside the engine), then advances the engine
one model step (4 control ticks, 24 physics steps). ``lockstep``: the step advances when every
live robot answered or the step deadline passed (sim time exact, runs repeatable). ``realtime``:
the 240 Hz physics is paced to the wall clock (boundary s at t0 + 0.1 s, control tick k of the
step not before t0 + 0.1 s + k / 40 s); a command that misses its deadline (``command_deadline_s``
after the boundary) is late and the previous command is kept.
A robot whose liveliness token disappears (or that never started) is deactivated in the world.
The episode record is saved every ``SAVE_EVERY`` model steps, so a partial record stays valid.

Run as ``python -m swarm_runtime.server_node RUN_DIR PORT`` (the launcher does it).
"""

from __future__ import annotations

import contextlib
import json
import queue
import signal
import sys
import time
from pathlib import Path

import numpy as np

from physics_server.observation import POSITION_CHANNELS
from swarm_common.atomic import atomic_write, atomic_write_json
from swarm_common.one_line import one_line
from swarm_runtime import codec
from swarm_runtime.bus import Keys, closing, declare_data_publisher, key_index, open_client
from swarm_runtime.config import RunConfig
from swarm_runtime.lifeline import ignore_stop_signals, unblock_stop_signals, watch_launcher
from swarm_runtime.stats import profiled

SAVE_EVERY = 10
PROGRESS_EVERY_S = 0.25
"""Wall-time spacing of the server's progress messages (the launcher redraws its line every 1 s)."""
AVOID_RADIUS = 0.12
"""Physically sensed range for separation, arena units (2 x the separation radius)."""


def _sleep_until(t: float) -> None:
    """Sleep until monotonic time ``t`` (no-op if it has passed)."""
    dt = t - time.monotonic()
    if dt > 0:
        time.sleep(dt)


class ServerNode:
    """One server process (see module docstring)."""

    def __init__(self, cfg: RunConfig, port: int, run_dir: Path):
        self.cfg, self.port, self.run_dir = cfg, port, run_dir
        self.keys = Keys(cfg.run_id)
        self.rh = codec.run_hash(cfg.run_id)
        # SimpleQueue (C): every command of every robot passes through it, ~2 N hand-offs per step.
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.alive: set[int] = set()
        # The robots the launcher starts; liveliness tokens of any other id are ignored (and counted).
        self.expected_robots: frozenset[int] = frozenset(range(cfg.robots)) - frozenset(cfg.absent)
        self.ever_alive: set[int] = set()
        self.deaths: dict[int, dict] = {}
        # Robots whose token first came after the start-up wait: the world deactivated them at the
        # episode's reset, so they join at the next episode (reported, not silently inactive).
        self.late_starts: dict[int, dict] = {}
        self.startup_over = False
        self.rejected: dict[str, int] = {}
        self.last_command: dict[int, tuple[int, int]] = {}  # per robot: (episode, step) last taken
        self.late_commands = 0
        self.missing_commands = 0
        self.expected_commands = 0
        self.step_overruns = 0
        self.ticks = 0
        self.episodes_done: list[int] = []
        self.recorder_up = False
        self.aborted = ""
        self.at = (-1, -1)  # (episode, model step) the server is at, for an abort reason
        self.unsaved_frames = False  # the open episode stepped frames its file does not hold yet
        self.episode_open = False  # an episode was reset and has not run to its end
        self.wait_s = 0.0  # time spent collecting commands
        self.physics_s = 0.0  # time spent in the engine (advancing; realtime pacing sleeps excluded)
        self.step_waits: list[float] = []  # per model step: state out -> commands in, s
        self.stepping_s = 0.0  # wall time of the stepping loops (episode resets excluded)

    def _on_cmd(self, sample) -> None:
        self.events.put(("cmd", sample.payload.to_bytes(), key_index(sample.key_expr)))

    def _on_recorder(self, sample) -> None:
        self.recorder_up = not str(sample.kind).endswith("DELETE")

    def _on_alive(self, sample) -> None:
        self.events.put(("alive", str(sample.kind), key_index(sample.key_expr)))

    def _drain(self, timeout: float, step: int, episode: int, commands: dict) -> None:
        """Handle one event (waiting up to ``timeout``); commands for ``step`` go to ``commands``."""
        try:
            kind, payload, who = self.events.get(timeout=max(timeout, 0.0))
        except queue.Empty:
            return
        if kind == "alive":
            if who is None or who not in self.expected_robots:  # not a robot this run started
                self._reject("unknown_robot_token")
                return
            if payload.endswith("DELETE"):
                if who in self.alive:
                    self.alive.discard(who)
                    self.deaths[who] = {"episode": episode, "step": step}
            elif who not in self.deaths:
                if self.startup_over and who not in self.ever_alive:
                    self.late_starts[who] = {"episode": episode, "step": step}
                self.alive.add(who)
                self.ever_alive.add(who)
            return
        try:
            cmd = codec.decode_command(payload, self.rh, self.cfg.robots)
        except codec.MessageRejected as exc:
            self._reject(exc.reason)
            return
        if who != cmd.sender:
            self._reject("sender_mismatch")
        elif (cmd.episode, cmd.step) > (episode, step):  # no state of that step went out yet
            self._reject("out_of_range")
        elif (cmd.episode, cmd.step) <= self.last_command.get(cmd.sender, (-1, -2)):
            # A robot answers each state once, in order: a repeat is a replay, and counting it
            # (late, or as the step's command) would let anyone on the bus move the statistics.
            self._reject("replayed")
        else:
            self.last_command[cmd.sender] = (cmd.episode, cmd.step)
            if cmd.episode == episode and cmd.step == step:
                commands[cmd.sender] = cmd.acc
            elif cmd.episode == episode:
                self.late_commands += 1

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def run(self) -> None:
        """Wait for the robots, run every episode, say stop; always close the session."""
        from physics_server.graphs import get_graph
        from physics_server.server import EngineConfig, SwarmEngine

        cfg = self.cfg
        from physics_server.worlds import get_world

        world = get_world(cfg.world)
        engine_cfg = EngineConfig(n_robots=cfg.robots, task=cfg.task, graph=cfg.graph, seed=cfg.seed,
                                  control_hz=int(round(cfg.ticks_per_step / 0.1)), gui=cfg.gui,
                                  v_ref=world.v_ref, layout_spacing=world.pointmass.layout_spacing)
        self.dynamic_graph = get_graph(cfg.graph).dynamic
        session = open_client(self.port)
        with closing(session), SwarmEngine(engine_cfg) as engine:
            self.session = session
            self.pub_state = [declare_data_publisher(session, self.keys.state(i)) for i in range(cfg.robots)]
            self.pub_progress = session.declare_publisher(self.keys.progress())  # a lost update is harmless
            self.pub_control = declare_data_publisher(session, self.keys.control())  # "stop" must arrive
            subs = [session.declare_subscriber(self.keys.cmd("*"), self._on_cmd),
                    session.liveliness().declare_subscriber(self.keys.all_robots_alive(), self._on_alive,
                                                            history=True),
                    session.liveliness().declare_subscriber(self.keys.recorder_alive(), self._on_recorder,
                                                            history=True)]
            token = session.liveliness().declare_token(self.keys.server_alive())
            stats = {}
            try:
                startup_s = self._wait_for_robots()
                t_run = time.monotonic()
                sim_s = 0.0
                for episode in range(cfg.episodes):
                    sim_s += self._episode(engine, episode)
                    if self.aborted:
                        break
                    self.episodes_done.append(episode)
                wall = time.monotonic() - t_run
                # Real-time factor over the stepping loops: sim time / the wall time it took; the
                # episode resets and the pre-episode subscription round are outside simulated time.
                stats = {"startup_s": startup_s, "wall_s": wall, "stepping_wall_s": self.stepping_s,
                         "sim_s": sim_s,
                         "real_time_factor": sim_s / self.stepping_s if self.stepping_s > 0 else None,
                         "real_time_factor_with_resets": sim_s / wall if wall > 0 else None}
            except BaseException as exc:  # stopped by a signal, the bus gone, or a failure: say why
                self.aborted = self.aborted or abort_reason(exc, *self.at)
                raise
            finally:
                ignore_stop_signals()  # a second stop signal must not cut server.json short
                with contextlib.suppress(OSError):  # (a full disk must not cost server.json too)
                    self._save_unsaved_frames(engine)
                with contextlib.suppress(Exception):  # the bus may be gone: the record comes first
                    self._control({"kind": "stop"})
                self._write_stats(stats)
                token.undeclare()
                for s in subs:
                    s.undeclare()

    def _control(self, body: dict) -> None:
        body = dict(body, run=self.cfg.run_id)
        self.pub_control.put(json.dumps(body))

    def _wait_for_robots(self) -> float:
        t0 = time.monotonic()
        deadline = t0 + self.cfg.startup_timeout_s
        last_beat = 0.0
        while ((self.alive < self.expected_robots or not self.recorder_up)
               and time.monotonic() < deadline):
            if time.monotonic() - last_beat > 0.5:
                self._control({"kind": "wait"})
                self.pub_progress.put(json.dumps({"kind": "wait", "alive": len(self.alive)}))
                last_beat = time.monotonic()
            self._drain(0.05, -1, -1, {})
        self.startup_over = True
        return time.monotonic() - t0

    def _episode(self, engine, episode: int) -> float:
        """Run one episode (one bus round trip per model step); returns its simulated seconds."""
        cfg = self.cfg
        self.at = (episode, -1)
        engine.reset(episode)
        self.episode_open = True
        for i in range(cfg.robots):
            if i not in self.alive:
                engine.deactivate(i)
        self._pre_episode_step(engine, episode)
        ep_dir = self.run_dir / "episodes"
        ep_dir.mkdir(parents=True, exist_ok=True)
        period = 0.1 / cfg.ticks_per_step  # control tick, s
        t_start = t_boundary = time.monotonic()  # wall time of the first model-step boundary
        last_progress = -float("inf")
        for step in range(cfg.steps):
            self.at = (episode, step)
            if not self.alive:  # nobody left to serve (all died, or the router went away)
                self.aborted = f"no live robots at episode {episode}, step {step}"
                self._save(engine, ep_dir / f"episode_{episode:03d}.npz")
                self.stepping_s += time.monotonic() - t_start
                return step * 0.1
            view = engine.observe()
            t_wait = time.monotonic()
            self._publish_states(view, episode, step, final=step == cfg.steps - 1)
            commands: dict[int, np.ndarray] = {}
            if cfg.clock == "lockstep":
                deadline = t_wait + cfg.step_deadline_s
            else:
                # Due command_deadline_s after the boundary, but never less than half a control period
                # after the state went out (after an overrun the robots still get time to answer).
                deadline = max(t_start + step * 0.1 + cfg.command_deadline_s, t_wait + 0.5 * period)
            while not self.alive <= commands.keys():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._drain(remaining, step, episode, commands)
            while not self.events.empty():  # liveliness changes and stragglers of this step
                self._drain(0.0, step, episode, commands)
            t_phys = time.monotonic()
            self.wait_s += t_phys - t_wait
            self.step_waits.append(t_phys - t_wait)
            self.expected_commands += len(self.alive)
            self.missing_commands += sum(1 for i in self.alive if i not in commands)
            active = engine.active  # [N] bool
            for i in range(cfg.robots):
                if i not in self.alive and active[i]:
                    engine.deactivate(i)  # died (liveliness token gone): inactive from now on
            # Missing commands keep the previous one (engine.apply: None -> keep).
            engine.apply({i: commands.get(i) for i in range(cfg.robots)})
            if cfg.clock == "lockstep":
                engine.advance_model_step()
                self.unsaved_frames = True
                self.physics_s += time.monotonic() - t_phys
                self.ticks += cfg.ticks_per_step
            else:  # 240 Hz physics paced to the wall clock: tick k starts no earlier than boundary + k/40 s
                boundary = t_start + step * 0.1
                for k in range(cfg.ticks_per_step):
                    _sleep_until(boundary + k * period)
                    t_tick = time.monotonic()
                    engine.advance_control_tick()
                    self.unsaved_frames = True  # (a frame is recorded at the step's last tick)
                    self.physics_s += time.monotonic() - t_tick
                    self.ticks += 1
                if time.monotonic() > boundary + 0.1:
                    self.step_overruns += 1  # the next state goes out late
                _sleep_until(boundary + 0.1)
            t_boundary = time.monotonic()  # the wall time at which step + 1 begins
            # The progress line is redrawn once a second: a few updates a second (and the last
            # step) are enough, and each costs a collective-state pass over the swarm.
            if t_boundary - last_progress >= PROGRESS_EVERY_S or step + 1 == cfg.steps:
                last_progress = t_boundary
                _, u = engine.collective()
                self.pub_progress.put(json.dumps({"kind": "step", "episode": episode, "step": step + 1,
                                                  "utility": u, "alive": len(self.alive),
                                                  "wall_s": time.monotonic() - t_start}))
            if (step + 1) % SAVE_EVERY == 0 or step + 1 == cfg.steps:
                self._save(engine, ep_dir / f"episode_{episode:03d}.npz")
        self.stepping_s += t_boundary - t_start  # first boundary -> last boundary
        self.episode_open = False
        return cfg.steps * 0.1

    def _pre_episode_step(self, engine, episode: int) -> None:
        """Step -1: every robot learns whom to listen to and answers once subscribed, so no memory
        of step 0 can be sent before its receivers subscribed."""
        self._publish_states(engine.observe(), episode, -1, final=False)
        commands: dict[int, np.ndarray] = {}
        deadline = time.monotonic() + self.cfg.pre_episode_wait_s
        while not self.alive <= set(commands) and time.monotonic() < deadline:
            self._drain(deadline - time.monotonic(), -1, episode, commands)

    def _publish_states(self, view, episode: int, step: int, final: bool) -> None:
        """One state message per live robot for model step ``step`` (-1: pre-episode round)."""
        pos = view.obs[:, POSITION_CHANNELS]  # [N, 2]
        active = view.active  # [N]
        adjacency = view.adjacency  # [N, N] bool
        listen = adjacency  # [N, N]
        if self.dynamic_graph:  # neighbours may change: also listen to likely future ones (2 hops)
            listen = listen | ((adjacency.astype(np.int32) @ adjacency.astype(np.int32)) > 0)
        diff = pos[None, :, :] - pos[:, None, :]  # [N, N, 2]: j minus i
        near = (np.linalg.norm(diff, axis=-1) < AVOID_RADIUS) & active[None, :] & active[:, None]  # [N, N]
        np.fill_diagonal(near, False)
        # Whole-swarm numpy passes, then cheap per-robot slices: per-robot numpy calls (nonzero,
        # boolean indexing, casts) used to be most of this function at N = 108.
        avoid_all = diff[near].astype(np.float32)  # [sum_i M_i, 2], robot i's rows in order
        avoid_end = np.cumsum(near.sum(axis=1)).tolist()  # row i ends at avoid_end[i]
        listen_rows, listen_cols = np.nonzero(listen)
        listen_end = np.cumsum(np.bincount(listen_rows, minlength=self.cfg.robots)).tolist()
        listen_ids = listen_cols.tolist()
        for i in range(self.cfg.robots):
            if i not in self.alive:
                continue
            start_avoid = avoid_end[i - 1] if i else 0
            start_listen = listen_end[i - 1] if i else 0
            payload = codec.encode_state(self.rh, i, episode, step, view.obs[i], view.neighbors[i].tolist(),
                                         view.rel_pos[i], view.rel_vel[i], avoid_all[start_avoid:avoid_end[i]],
                                         listen_ids[start_listen:listen_end[i]], final, spec=self.cfg.wire)
            self.pub_state[i].put(payload)

    def _save(self, engine, path: Path) -> None:
        # np.savez writes to the handle as it would to the path
        atomic_write(path, lambda handle: engine.record.save(handle, aborted=self.aborted))
        self.unsaved_frames = False

    def _save_unsaved_frames(self, engine) -> None:
        """After an abnormal end: the frames stepped since the last save (up to SAVE_EVERY - 1)
        go to the episode file too, so the record holds every frame the server stepped, and the
        open episode's file says why it ended."""
        if self.unsaved_frames or (self.aborted and self.episode_open):
            self._save(engine, self.run_dir / "episodes" / f"episode_{self.at[0]:03d}.npz")

    def _write_stats(self, extra: dict) -> None:
        never = sorted(set(range(self.cfg.robots)) - self.ever_alive)
        stats = dict(extra, aborted=self.aborted, ticks=self.ticks, episodes_done=self.episodes_done,
                     late_commands=self.late_commands, missing_commands=self.missing_commands,
                     expected_commands=self.expected_commands, wait_s=self.wait_s,
                     physics_s=self.physics_s,
                     step_wait_ms={f"p{q}": float(np.percentile(self.step_waits, q)) * 1e3 if self.step_waits else None
                                   for q in (50, 90, 99, 100)},
                     slow_steps=[(i, round(w * 1e3, 1)) for i, w in enumerate(self.step_waits) if w > 0.1][:20],
                     step_overruns=self.step_overruns,
                     rejected=self.rejected, deaths={str(k): v for k, v in self.deaths.items()},
                     never_started=never, late_starts={str(k): v for k, v in self.late_starts.items()})
        atomic_write_json(self.run_dir / "server.json", stats, indent=1)


def abort_reason(exc: BaseException, episode: int, step: int) -> str:
    """Why a run the server was serving ended early, one line (for server.json's ``aborted``)."""
    where = f"at episode {episode}, step {step}" if episode >= 0 else "before the first episode"
    if isinstance(exc, KeyboardInterrupt):
        return f"the server was stopped by a signal {where}"
    if isinstance(exc, ConnectionError):
        return f"the server lost the bus {where}: {one_line(exc, 160)}"
    return f"the server failed {where}: {type(exc).__name__}: {one_line(exc, 160)}"


def main(argv: list[str] | None = None) -> int:
    """Entry point of the server process: ``RUN_DIR PORT``."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m swarm_runtime.server_node RUN_DIR PORT", file=sys.stderr)
        return 2
    run_dir = Path(argv[0])
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        unblock_stop_signals()
        watch_launcher()
        cfg = RunConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
        with profiled(run_dir / "server.prof"):
            ServerNode(cfg, int(argv[1]), run_dir).run()
    except (KeyboardInterrupt, ConnectionError):
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
