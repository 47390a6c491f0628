"""`swarm-run`: start the router, the server and N robot processes, run, stop everything.

Start-up order matters for memory and correctness:
1. this process imports torch + agents and builds (or loads) the agent, exports it to the run folder
   (a planning controller: loads and checks the planner, exports planner.pt and its agent.pt);
2. the router and the server are started as separate (exec'ed) processes;
3. N robots are forked from this process BEFORE it opens any Zenoh session (fork shares the
   torch pages copy-on-write: ~4 MB per robot instead of ~150 MB); each child opens its own session;
4. only then does this process open its session: progress, the prediction recorder, liveliness.
Shutdown: wait for the server to finish, then SIGINT -> SIGTERM -> SIGKILL by PID for every child
(also on Ctrl-C), then summarize the run record. The command line itself is ``run_cli.py``.
"""

from __future__ import annotations

import contextlib
import gc
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

_T_IMPORT = time.monotonic()  # swarm-run start (this module is imported first)

from swarm_common.atomic import atomic_write_json
from swarm_runtime.config import RunConfig
from swarm_runtime.lifeline import LAUNCHER_PID_ENV, stop_signals_held
from swarm_runtime.run_monitor import BROKEN_RUN_EXIT_S, RunMonitor
from swarm_runtime.run_progress import silence_stream


def stop_processes(procs: list, grace_s: float = 3.0) -> None:
    """SIGINT, then SIGTERM, then SIGKILL each still-running child by PID, waiting between steps."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        running = [p for p in procs if _running(p)]
        if not running:
            return
        for p in running:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, sig)
        deadline = time.monotonic() + grace_s
        while time.monotonic() < deadline and any(_running(p) for p in running):
            time.sleep(0.05)
    for p in procs:
        _running(p)


def _running(p) -> bool:
    """Whether a Popen / multiprocessing.Process child still runs (reaps it if not)."""
    if isinstance(p, subprocess.Popen):
        return p.poll() is None
    if p.is_alive():
        return True
    p.join(0)
    return False


class Launcher:
    """One `swarm-run` invocation."""

    def __init__(self, cfg: RunConfig, run_dir: Path, quiet: bool = False, auto_port: bool = True,
                 view=None):
        self.cfg, self.run_dir, self.quiet, self.auto_port = cfg, run_dir, quiet, auto_port
        self.view_options, self.view = view, None  # live_view.ViewOptions; the LiveView once started
        self.procs: list = []
        self.t_launch = _T_IMPORT
        self.measure_memory = os.environ.get("SWARM_RUN_MEASURE_PSS") == "1"
        self.broken = False  # the server or the router died: stop the rest quickly

    def _prepare_planner(self):
        """A planning controller's checked planner (``planner_models.RunPlanner``), exported to the run
        folder (planner.pt, its manifest as planner_manifest.json, its agent as agent.pt) and loaded
        back from there; None for a state-only controller."""
        import shutil

        import torch

        from swarm_runtime.controllers import PLANNER_CONTROLLERS
        from swarm_runtime.planner_models import load_run_planner, planner_path

        if self.cfg.controller not in PLANNER_CONTROLLERS:
            return None
        torch.set_num_threads(1)
        method = self.cfg.controller
        source = planner_path(method, self.cfg.agent)
        loaded = load_run_planner(source, self.cfg.wire, method)
        path = self.run_dir / "planner.pt"
        loaded.planner.export(path, {**loaded.meta, "source": str(source)})
        if (source.parent / "manifest.json").is_file():
            shutil.copyfile(source.parent / "manifest.json", self.run_dir / "planner_manifest.json")
        loaded.planner.agent.export(self.run_dir / "agent.pt", {"source": str(source)})
        return load_run_planner(path, self.cfg.wire, method)  # every robot flies exactly the exported weights

    def _prepare_agent(self):
        import torch

        from agents.agent import Agent
        from agents.config import AgentConfig

        torch.set_num_threads(1)
        path = self.run_dir / "agent.pt"
        if self.cfg.agent:
            agent = Agent.load(self.cfg.agent)
            agent.export(path, {"source": str(self.cfg.agent)})
        else:
            agent = Agent(AgentConfig(), seed=self.cfg.seed)
            agent.export(path, {"source": "random-init", "seed": self.cfg.seed})
        agent.eval()
        return Agent.load(path)  # every robot steps exactly the exported weights

    def run(self) -> int:
        """Start, run, stop; returns the exit code."""
        from swarm_runtime.robot_process import run_robot

        run_dir = self.run_dir
        planner = self._prepare_planner()
        agent = self._prepare_agent() if planner is None else planner.planner.agent
        env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", **{LAUNCHER_PID_ENV: str(os.getpid())})
        self.logs = [open(run_dir / "router.log", "ab"), open(run_dir / "server.log", "ab")]
        # Every child is started with SIGINT / SIGTERM held (it unblocks them itself, see
        # lifeline.py): a Ctrl-C now waits until every child is tracked in self.procs, then fires.
        os.environ[LAUNCHER_PID_ENV] = str(os.getpid())  # inherited by the forked robots
        try:
            with stop_signals_held():
                router, server, robots, t_fork = self._start_children(run_robot, agent, planner, env)
        finally:
            os.environ.pop(LAUNCHER_PID_ENV, None)
        atomic_write_json(run_dir / "pids.json", {"launcher": os.getpid(), "router": router.pid, "server": server.pid,
                                                  "robots": {p.name.split("-")[1]: p.pid for p in robots}})
        fork_s = time.monotonic() - t_fork
        if self.view_options is not None:  # after the fork: no robot inherits the view's threads or sockets
            from swarm_runtime.live_view import start_view

            self.view = start_view(self.cfg, self.view_options, say_error)
        try:
            router_died = self._monitor(server, router, robots, t_fork, fork_s)
        finally:
            if self.view is not None:
                self.view.close()
        for log in self.logs:
            log.close()
        if router_died:
            self._record_abort(server, f"the Zenoh router exited unexpectedly (code {router.returncode})")
            say_error(f"swarm-run: error: the Zenoh router exited unexpectedly (code {router.returncode}); "
                      f"see {run_dir / 'router.log'}")
            return 1
        if server.returncode != 0:
            self._record_abort(server, f"the server exited with code {server.returncode} "
                                       f"({_last_message(run_dir / 'server.log')})")
            say_error(f"swarm-run: error: the server exited with code {server.returncode} "
                      f"({_last_message(run_dir / 'server.log')}); see {run_dir / 'server.log'}")
            return 1
        return 0

    def _record_abort(self, server: subprocess.Popen, reason: str) -> None:
        """Write why a broken run ended into server.json's ``aborted`` (the summary reads it there),
        with the server's own account after it; the server is stopped first, so it cannot overwrite
        the file afterwards (it writes server.json as it leaves, if it still can)."""
        from swarm_runtime.record import read_json

        stop_processes([server], grace_s=BROKEN_RUN_EXIT_S)
        path = self.run_dir / "server.json"
        stats = read_json(path)
        own = stats.get("aborted")
        stats["aborted"] = reason + (f"; {own}" if isinstance(own, str) and own else "")
        with contextlib.suppress(OSError):  # a full disk: stderr still says why
            atomic_write_json(path, stats, indent=1)

    def _start_children(self, run_robot, agent, planner, env: dict) -> tuple:
        """Router, server, then the robots forked from this process, each in its own process group
        and tracked in ``self.procs`` as soon as it exists; returns (router, server, robots, t_fork)."""
        from swarm_runtime import bus_auth

        # Fresh credentials for every role, before any process exists (removed by run_cli at the end).
        self.credentials_run_dir = self.run_dir if self.cfg.bus_auth else None
        if self.credentials_run_dir is not None:
            bus_auth.write_run_credentials(self.run_dir, self.cfg.run_id,
                                           [i for i in range(self.cfg.robots) if i not in self.cfg.absent])
        router = self._start_router(env)
        cfg, run_dir = self.cfg, self.run_dir  # the port may have changed
        server = subprocess.Popen([sys.executable, "-m", "swarm_runtime.server_node", str(run_dir), str(cfg.port)],
                                  env=bus_auth.environment_for(self.credentials_run_dir, bus_auth.SERVER, env),
                                  stdout=self.logs[1], stderr=subprocess.STDOUT, process_group=0)
        self.procs.append(server)
        gc.collect()
        gc.freeze()  # objects built so far are never scanned again: the children's GC leaves their pages shared
        t_fork = time.monotonic()
        ctx = multiprocessing.get_context("fork")
        robots = []
        for i in range(cfg.robots):
            if i in cfg.absent:
                continue
            proc = ctx.Process(target=run_robot, args=(i, cfg, cfg.port, agent, str(run_dir), planner),
                               name=f"robot-{i}")
            with bus_auth.credentials_in_environment(self.credentials_run_dir, bus_auth.robot_role(i)):
                proc.start()  # the forked robot reads its own credentials from the environment
            self.procs.append(proc)
            robots.append(proc)
            with contextlib.suppress(OSError):
                os.setpgid(proc.pid, proc.pid)  # the child does the same: whichever runs first
        return router, server, robots, t_fork

    def _start_router(self, env: dict) -> subprocess.Popen:
        """Start the router; with an auto-picked port, retry on another one if it was taken meanwhile."""
        from swarm_runtime.bus import free_port, port_open
        from swarm_runtime.bus_auth import router_file

        settings = [str(router_file(self.credentials_run_dir))] if self.credentials_run_dir is not None else []
        for attempt in range(3):
            port = self.cfg.port
            router = subprocess.Popen([sys.executable, "-m", "swarm_runtime.bus", "--router", str(port), *settings],
                                      env=env, stdout=self.logs[0], stderr=subprocess.STDOUT, process_group=0)
            self.procs.append(router)
            deadline = time.monotonic() + 10.0
            while not port_open(port) and router.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.2)  # an open port could belong to someone else: our router must still run
            if router.poll() is None and port_open(port):
                return router
            stop_processes([router])
            if not self.auto_port or attempt == 2:
                break
            self.cfg = self.cfg.with_(port=free_port())
            (self.run_dir / "config.json").write_text(json.dumps(self.cfg.to_dict(), indent=1))
        raise RuntimeError(f"the Zenoh router did not start on port {self.cfg.port}")

    def _monitor(self, server: subprocess.Popen, router: subprocess.Popen, robots: list, t_fork: float,
                 fork_s: float) -> bool:
        """Record predictions and print progress until the server is done and the robots have left;
        returns whether the router died first."""
        return RunMonitor(self, server, router, robots, t_fork, fork_s).run()


def say_error(line: str) -> None:
    """Print one line to stderr; a closed stderr is silenced, not raised (the run's exit code and
    record carry the outcome)."""
    try:
        print(line, file=sys.stderr, flush=True)
    except OSError:
        silence_stream(sys.stderr)


def _last_message(log: Path) -> str:
    """The last line of a child's log that says something (PyBullet prints a build banner)."""
    with contextlib.suppress(OSError):
        for line in reversed(log.read_text(errors="replace").strip().splitlines()):
            if line.strip() and not line.startswith("pybullet build time"):
                return line.strip()
    return "no output"


if __name__ == "__main__":
    from swarm_runtime.run_cli import main

    sys.exit(main())
