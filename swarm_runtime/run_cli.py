"""The `swarm-run` command line: flags -> a validated RunConfig and run folder, then ``Launcher``.

Everything that can be refused is refused here, before a child process exists or a file is
written: flags, the deploy checkpoint (``--agent``, whose widths must match the run's
``WireSpec``), the world settings, the run folder.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import sys
import time
from dataclasses import fields
from pathlib import Path

from swarm_common.atomic import atomic_write_json
from swarm_runtime.bus_auth import remove_run_credentials
from swarm_runtime.config import CLOCKS, CONTROLLERS, FAULT_PRESETS, FaultConfig, RunConfig
from swarm_runtime.launcher import BROKEN_RUN_EXIT_S, Launcher, say_error, silence_stream, stop_processes
from swarm_runtime.wire_spec import WireSpec


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        say_error(f"swarm-run: error: {message}")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    """The `swarm-run` command line."""
    # The registries import scipy (~0.5 s): here, inside main's Ctrl-C handling, not at import.
    from physics_server.graphs import GRAPHS
    from physics_server.tasks import TASK_NAMES

    p = _Parser(prog="swarm-run", description="Run a CS-JEPA swarm on the Zenoh bus.")
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--faults", choices=FAULT_PRESETS, default="combined")
    p.add_argument("--controller", choices=CONTROLLERS, default="nominal")
    p.add_argument("--clock", choices=CLOCKS, default="lockstep")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--steps", type=int, default=200, help="model steps per episode (0.1 s each)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/<run id>)")
    p.add_argument("--gui", action="store_true")
    p.add_argument("--agent", type=Path, default=None, help="deploy checkpoint (default: random init from --seed)")
    p.add_argument("--port", type=int, default=0, help="router port (default: a free one)")
    p.add_argument("--task", choices=TASK_NAMES, default="flocking", help="collective task (physics_server.tasks)")
    p.add_argument("--graph", choices=sorted(GRAPHS), default="small_world",
                   help="communication graph (physics_server.graphs)")
    p.add_argument("--deadline", type=float, default=2.0, help="lockstep wait per model step, seconds")
    p.add_argument("--command-deadline", type=float, default=0.05,
                   help="realtime: commands are due this long after each model-step boundary, seconds")
    p.add_argument("--startup-timeout", type=float, default=30.0)
    p.add_argument("--absent", type=int, nargs="*", default=[],
                   help="fault injection: robot ids that are never started")
    g = p.add_argument_group("fault parameters (override the preset)")
    for f in fields(FaultConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.type in (bool, "bool"):
            g.add_argument(flag, dest=f"fault_{f.name}", action=argparse.BooleanOptionalAction, default=None)
        else:
            g.add_argument(flag, dest=f"fault_{f.name}", type=int if f.type in (int, "int") else float, default=None)
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--no-bus-auth", action="store_true",
                   help="no bus credentials or access control (only to measure their cost: anyone on the host "
                        "can then publish on the run's bus)")
    return p


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """Resolve the command line into a RunConfig (ValueError on a bad combination)."""
    overrides = {f.name: getattr(args, f"fault_{f.name}") for f in fields(FaultConfig)
                 if getattr(args, f"fault_{f.name}") is not None}
    fault = FaultConfig.from_dict({**vars(FaultConfig.preset(args.faults)), **overrides})
    _check_loss_flags(overrides, fault)
    run_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}"
    return RunConfig(robots=args.robots, faults=args.faults, fault=fault, controller=args.controller,
                     clock=args.clock, episodes=args.episodes, steps=args.steps, seed=args.seed,
                     task=args.task, graph=args.graph, gui=args.gui,
                     agent=str(args.agent) if args.agent else None, port=args.port, run_id=run_id,
                     step_deadline_s=args.deadline, command_deadline_s=args.command_deadline, startup_timeout_s=args.startup_timeout,
                     absent=tuple(args.absent), wire=WireSpec.default(), bus_auth=not args.no_bus_auth)


def main(argv: list[str] | None = None) -> int:
    """`swarm-run` entry point."""
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM cleans up like Ctrl-C
    try:
        return _main(argv)
    except KeyboardInterrupt:  # before any child exists (imports, checks): nothing to stop
        say_error("\nswarm-run: interrupted")
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    from agents.checkpoint import CheckpointError  # imports torch: after the cheap flag checks

    try:
        cfg = config_from_args(args)
        if args.agent is not None:
            _check_agent(args.agent, cfg.wire)
        _check_engine_config(cfg)
        _check_world_observation(cfg.wire)
        _check_display(cfg.gui)
        run_dir = args.out if args.out is not None else Path("runs") / cfg.run_id
        _check_out_dir(run_dir)
    except (ValueError, CheckpointError) as exc:
        say_error(f"swarm-run: error: {exc}")
        return 2
    if cfg.port == 0:
        from swarm_runtime.bus import free_port

        cfg = cfg.with_(port=free_port())
    elif _port_taken(cfg.port):
        say_error(f"swarm-run: error: port {cfg.port} is already in use")
        return 2
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1))
    except OSError as exc:
        say_error(f"swarm-run: error: cannot write the run record to {run_dir}: {exc}")
        return 2
    launcher = Launcher(cfg, run_dir, quiet=args.quiet, auto_port=args.port == 0)
    code = 1
    try:
        code = launcher.run()
    except KeyboardInterrupt:
        say_error("\nswarm-run: interrupted, stopping every process")
        code = 130
    except Exception as exc:  # a failure of the run itself: one line, then clean up
        say_error(f"swarm-run: error: {type(exc).__name__}: {exc}")
        code = 1
    finally:
        # A second Ctrl-C must not cut the clean-up short: children would be left running.
        handlers = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
        stop_processes(launcher.procs, grace_s=BROKEN_RUN_EXIT_S if launcher.broken else 3.0)
        remove_run_credentials(run_dir)  # the passwords die with the run
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    return _finish(run_dir, code)


def _port_taken(port: int) -> bool:
    from swarm_runtime.bus import port_open  # imports zenoh: only once the flags are known good

    return port_open(port)


def _check_agent(path: Path, wire: WireSpec) -> None:
    """Load the deploy checkpoint once before anything is written (CheckpointError if it is bad); its
    widths must be the run's (ValueError naming each width that differs)."""
    from agents.agent import Agent

    if not path.is_file():
        raise ValueError(f"--agent {path}: no such file")
    mismatches = wire.mismatches(WireSpec.from_agent_config(Agent.load(path).cfg))
    if mismatches:
        raise ValueError(f"--agent {path}: the agent's widths do not match the run's messages "
                         f"(agent != run): {', '.join(mismatches)}")


def _check_world_observation(wire: WireSpec) -> None:
    """The state message carries the world's observation: its width must be the run's."""
    from physics_server.observation import OBS_DIM

    if wire.obs_width != OBS_DIM:
        raise ValueError(f"the run's observation width {wire.obs_width} is not the world's ({OBS_DIM} channels)")


def _check_out_dir(run_dir: Path) -> None:
    """A run folder must be new or empty: an earlier record (or anything else) is never overwritten."""
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"--out {run_dir} exists and is not a folder")
    if (run_dir / "config.json").exists():
        raise ValueError(f"{run_dir} already holds a run record")
    if run_dir.is_dir() and any(run_dir.iterdir()):
        raise ValueError(f"--out {run_dir} is not empty; give a new or an empty folder")
    for parent in run_dir.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"--out {run_dir}: {parent} is not a folder")
            break


def _check_loss_flags(overrides: dict, fault: FaultConfig) -> None:
    """A loss flag of the model that is not in use would be ignored in silence: refuse it."""
    bursty = [name for name in overrides if name.startswith("ge_")]
    if fault.burst and "loss_prob" in overrides:
        raise ValueError("--loss-prob has no effect with --burst (Gilbert-Elliott loss); "
                         "set --ge-loss-good / --ge-loss-bad instead")
    if not fault.burst and bursty:
        flags = " ".join("--" + name.replace("_", "-") for name in bursty)
        raise ValueError(f"{flags} only apply with --burst (Gilbert-Elliott loss)")


def _check_engine_config(cfg: RunConfig) -> None:
    """Reject settings the world engine would refuse (unknown task/graph, too few robots) up front."""
    from physics_server.engine_config import EngineConfig  # not .server: that imports pybullet

    try:
        EngineConfig(n_robots=cfg.robots, task=cfg.task, graph=cfg.graph, seed=cfg.seed,
                     control_hz=int(round(cfg.ticks_per_step / 0.1)), gui=cfg.gui)
    except ValueError as exc:  # e.g. too few robots for the graph: name the world (often the defaults)
        raise ValueError(f"--task {cfg.task} --graph {cfg.graph} --robots {cfg.robots}: {exc}") from None


def _check_display(gui: bool, platform: str = sys.platform, environ=os.environ) -> None:
    """``--gui`` on Linux needs an X display (PyBullet's window is X11/GLX; XWayland sets DISPLAY too):
    without one the window fails in the server only after the router and every robot have started."""
    if gui and platform.startswith("linux") and not environ.get("DISPLAY"):
        raise ValueError("--gui needs a display and DISPLAY is not set; run without --gui (DIRECT physics) "
                         "or under xvfb-run")


def _finish(run_dir: Path, code: int) -> int:
    """Summarize the record (also a partial one), print and write summary.json."""
    from swarm_runtime.record import load_record, read_json
    from swarm_runtime.stats import format_summary, summarize

    try:
        summary = summarize(load_record(run_dir))
    except (ValueError, OSError, TypeError, KeyError, AttributeError) as exc:  # a damaged record
        say_error(f"swarm-run: error: cannot summarize {run_dir}: {type(exc).__name__}: {exc}")
        return code or 1
    messages = summary["messages"]
    for reason, count in read_json(run_dir / "launch.json").get("recorder_rejected", {}).items():
        if isinstance(count, int) and count:
            messages["rejected_by_reason"][reason] = messages["rejected_by_reason"].get(reason, 0) + count
            messages["rejected"] += count
    try:
        atomic_write_json(run_dir / "summary.json", summary, indent=1)
    except OSError as exc:  # e.g. a full disk: the summary is still printed below
        say_error(f"swarm-run: error: cannot write {run_dir / 'summary.json'}: {exc}")
        code = code or 1
    aborted = code == 0 and bool(summary["aborted"])
    try:
        print(format_summary(summary))
        print(f"run record: {run_dir}", flush=True)
    except BrokenPipeError:  # `swarm-run ... | head` closed stdout; the record and summary.json are written
        silence_stream(sys.stdout)  # so the exit flush cannot raise
        code = code or 141  # a failure code wins; else exit like a program stopped by SIGPIPE
    if aborted:
        say_error(f"swarm-run: error: the run was aborted ({summary['aborted']})")
        return 1
    return code


if __name__ == "__main__":
    sys.exit(main())
