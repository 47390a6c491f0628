"""The `swarm-run` command line: flags -> a validated RunConfig and run folder, then ``Launcher``.

Everything that can be refused is refused here, before a child process exists or a file is
written: flags, the deploy checkpoint (``--agent``, whose widths must match the run's
``WireSpec``) or, for a planning controller, its planner (``planner_models``: the shipped one or
``--agent DIR``), the world settings, the run folder.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
from pathlib import Path

from swarm_common.atomic import atomic_write_json
from swarm_common.cli import UsageError, configure_logging, verbosity
from swarm_runtime.bus_auth import remove_run_credentials
from swarm_runtime.config import RunConfig
from swarm_runtime.controllers import PLANNER_CONTROLLERS
from swarm_runtime.launcher import Launcher, say_error, silence_stream, stop_processes
from swarm_runtime.run_monitor import BROKEN_RUN_EXIT_S
from swarm_runtime.run_flags import PROG, RUNS_FOLDER, build_parser, config_from_args
from swarm_runtime.wire_spec import WireSpec

log = logging.getLogger("swarm_runtime.run_cli")  # not __name__: that is "__main__" under python -m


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
    try:
        args = build_parser().parse_args(argv)
    except UsageError as exc:  # a bad flag or value: one line
        say_error(str(exc))
        return exc.code
    except SystemExit as exc:  # --help printed
        return int(exc.code or 0)
    with configure_logging(PROG, args, ("swarm_runtime",)):
        return _run(args)


def _run(args) -> int:
    from agents.checkpoint import CheckpointError  # imports torch: after the cheap flag checks

    try:
        cfg = config_from_args(args)
        given = {item.key for item in args.overrides}
        if "controller" not in given and cfg.agent is not None:
            cfg = cfg.with_(controller=_controller_of_agent(Path(cfg.agent), cfg.controller))
        notes: list[tuple[int, str]] = []  # (log level, text), said once every check passed: refusals stay one line
        if cfg.controller in PLANNER_CONTROLLERS:
            cfg = _planner_world(cfg, _check_planner(cfg, notes), "world" in given, notes)
        elif cfg.agent is not None:
            _check_agent(Path(cfg.agent), cfg.wire)
        _check_engine_config(cfg)
        _check_world_observation(cfg.wire)
        _check_display(cfg.gui)
        run_dir = args.out if args.out is not None else RUNS_FOLDER / cfg.run_id
        _check_out_dir(run_dir)
        view = _view_options(args)
    except (ValueError, CheckpointError) as exc:
        say_error(f"swarm-run: error: {exc}")
        return 2
    for level, note in notes:
        log.log(level, note)
    _log_plan(cfg, run_dir)
    auto_port = cfg.port == 0
    if auto_port:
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
    launcher = Launcher(cfg, run_dir, quiet=verbosity(args) > logging.INFO, auto_port=auto_port, view=view)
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


def _log_plan(cfg: RunConfig, run_dir: Path) -> None:
    """-v: the resolved config, the run folder and what the record will hold."""
    from swarm_runtime.stats import prediction_record_bytes

    log.debug("resolved run config: %s", json.dumps(cfg.to_dict()))
    log.debug("run folder: %s", run_dir.absolute())
    size = prediction_record_bytes(cfg) / 1e6
    log.debug("--record %s: predictions.msgpack about %.0f MB%s", cfg.record, size,
              "" if cfg.record == "full" else ", deleted once the summary is written")


def _view_options(args):
    """--view / --view-port / --view-save as live_view.ViewOptions (ValueError on a bad combination)."""
    from swarm_runtime.live_view import ViewOptions

    if args.view_port is not None and not args.view:
        raise ValueError("--view-port only applies with --view")
    save = args.view_save
    if save is not None:
        if save.is_dir():
            raise ValueError(f"--view-save {save} is a folder; give a file name such as {save / 'run.mcap'}")
        save = save if save.suffix else save.with_name(save.name + ".mcap")
    return ViewOptions(serve=args.view, port=args.view_port or 0, save=save)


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


def _check_planner(cfg: RunConfig, notes: list[tuple[int, str]]) -> dict:
    """The planner a planning controller flies, loaded and checked once before anything is written
    (ValueError / CheckpointError, one line naming the file and how to make the right one); its meta."""
    from swarm_runtime.planner_models import load_run_planner, planner_path

    path = planner_path(cfg.controller, cfg.agent)
    meta = load_run_planner(path, cfg.wire, cfg.controller).meta
    notes.append((logging.INFO, f"controller {cfg.controller}: every robot plans with the learned planner {path}"
                                f"{' (shipped with the package)' if cfg.agent is None else ''}"))
    return meta


def _controller_of_agent(path: Path, default: str) -> str:
    """``--agent`` without ``--controller``: a planner (a folder holding planner.pt, or the file)
    flies its own method's controller, any other file the nominal law (and is checked as a deploy
    checkpoint); a folder without a planner keeps ``default`` (and is refused as such)."""
    from agents.checkpoint import PLANNER_KIND, peek_kind
    from agents.planner import Planner
    from swarm_runtime.planner_models import PLANNER_FILE

    file = path / PLANNER_FILE if path.is_dir() else path
    if not file.is_file() or peek_kind(file) != PLANNER_KIND:
        return default if path.is_dir() else "nominal"
    method = Planner.load_meta(file).get("method")
    if method not in PLANNER_CONTROLLERS:
        raise ValueError(f"--agent {path}: the planner names no known method ({method!r}); pass --controller")
    return method


def _planner_world(cfg: RunConfig, meta: dict, world_given: bool, notes: list[tuple[int, str]]) -> RunConfig:
    """A planner flies the world it was trained in unless ``--world`` says otherwise (then a warning)."""
    trained = meta.get("world")
    if trained is None or trained == cfg.world:
        return cfg
    if world_given:
        notes.append((logging.WARNING, f"the {cfg.controller} planner was trained in world {trained}; flying "
                                       f"world {cfg.world} as --world asks"))
        return cfg
    notes.append((logging.INFO, f"flying world {trained}, the one the {cfg.controller} planner was trained in "
                                f"(--world to change)"))
    return cfg.with_(world=trained)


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


def _check_engine_config(cfg: RunConfig) -> None:
    """Reject settings the world engine would refuse (unknown task/graph, too few robots) up front."""
    from physics_server.engine_config import EngineConfig  # not .server: that imports pybullet
    from physics_server.worlds import get_world

    try:
        EngineConfig(n_robots=cfg.robots, task=cfg.task, graph=cfg.graph, seed=cfg.seed,
                     control_hz=int(round(cfg.ticks_per_step / 0.1)), gui=cfg.gui,
                     v_ref=get_world(cfg.world).v_ref, layout_spacing=get_world(cfg.world).pointmass.layout_spacing)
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
    from swarm_runtime.record import load_record, read_json, trim_record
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
    else:  # what --record summary / none leave out goes only once the summary is safe
        trim_record(run_dir, summary.get("record", "full"))
    aborted = code == 0 and bool(summary["aborted"])
    try:
        print(format_summary(summary))
        mode = summary.get("record", "full")
        print(f"run record: {run_dir}" + ("" if mode == "full" else f" (--record {mode})"), flush=True)
    except BrokenPipeError:  # `swarm-run ... | head` closed stdout; the record and summary.json are written
        silence_stream(sys.stdout)  # so the exit flush cannot raise
        code = code or 141  # a failure code wins; else exit like a program stopped by SIGPIPE
    if aborted:
        say_error(f"swarm-run: error: the run was aborted ({summary['aborted']})")
        return 1
    return code


if __name__ == "__main__":
    sys.exit(main())
