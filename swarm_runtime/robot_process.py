"""The body of one robot process: threads, signals, process group, profiling around a ``RobotNode``.

The launcher forks each robot after it built the agent (and planner) and before any Zenoh session
existed; the child limits itself to one torch / OpenMP thread and a one-worker Zenoh runtime, takes
its own process group (a terminal Ctrl-C reaches only the launcher, which stops the children), and
exits quietly on SIGINT / SIGTERM once its stats file is written.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

from swarm_runtime.config import RunConfig
from swarm_runtime.lifeline import ignore_stop_signals, unblock_stop_signals, watch_launcher
from swarm_runtime.robot import RobotNode
from swarm_runtime.stats import profiled

ZENOH_ROBOT_RUNTIME = "(rx: (handover: app), acc: (handover: app), net: (handover: app), app: (worker_threads: 1))"
"""Zenoh runtime of a robot process (RON, the ZENOH_RUNTIME environment variable)."""


def run_robot(me: int, cfg: RunConfig, port: int, agent, out_dir: str, planner=None) -> None:
    """Process body of robot ``me`` (called in a freshly forked child); ``planner``: the
    ``planner_models.RunPlanner`` of a planning controller (loaded before the fork, like ``agent``)."""
    import torch

    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"
    # Small Zenoh runtime per robot (read when this child opens its first Zenoh session): one worker
    # thread, the other pools hand over to it; a robot moves a few hundred small messages a second.
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_ROBOT_RUNTIME)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    with profiled(Path(out_dir) / "robots" / f"{me}.prof", me == 0):
        try:
            os.setpgid(0, 0)  # own process group: a terminal Ctrl-C reaches only the launcher
            unblock_stop_signals()  # blocked by the launcher while it forked
            watch_launcher()
            node = RobotNode(me, cfg, port, agent, Path(out_dir), planner)
            node.run()
        except (KeyboardInterrupt, OSError):  # stopped; no router (ConnectionError); or a stats file
            pass  # that could not be written (a full disk), which the summary reports
        finally:
            # The launcher's SIGTERM may follow its SIGINT while this process is already on its way
            # out; raised during interpreter teardown it only printed a traceback.
            ignore_stop_signals()
