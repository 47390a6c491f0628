"""`swarm-run`'s flags: every RunConfig and FaultConfig field is a ``--set`` key (``robots``,
``steps``, ``fault.loss_prob``, ...), the explicit flags (``--robots``, ``--loss-prob``, ...) are
its aliases, all applied in command-line order; ``config_from_args`` resolves them into a
validated RunConfig (ValueError, one line, on a bad key, value or combination).

``--faults PRESET`` picks the preset the ``fault.*`` keys override, wherever it stands.
"""

from __future__ import annotations

import argparse
import secrets
import time
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Any, Callable

from swarm_common.cli import (Assignment, OneLineParser, add_alias, add_set_option, add_verbosity_flags, bool_value,
                               float_value, int_value)
from swarm_runtime.config import (CLOCKS, CONTROLLER_NAMES, FAULT_PRESETS, MAX_ROBOTS, RECORD_MODES, FaultConfig,
                                  RunConfig)
from swarm_runtime.controllers import DEFAULT_CONTROLLER
from swarm_runtime.wire_spec import WireSpec

PROG = "swarm-run"
RUNS_FOLDER = Path("runs") / "swarm"
"""Where a run's folder goes without ``--out``: ``runs/swarm/<run id>`` (training runs use runs/)."""
FAULT_PREFIX = "fault."
_NOT_KEYS = {"run_id", "wire", "fault"}  # set by the launcher, not by a user


def _optional_text(text: str) -> str | None:
    return None if text.strip().lower() in ("", "none", "null") else text


def _int_tuple(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


_PARSERS: dict[str, Callable[[str], Any]] = {"int": int_value, "float": float_value, "bool": bool_value, "str": str,
                                             "str | None": _optional_text, "tuple[int, ...]": _int_tuple}
RUN_KEYS: dict[str, Callable[[str], Any]] = {f.name: _PARSERS[f.type] for f in fields(RunConfig)
                                             if f.name not in _NOT_KEYS}
FAULT_KEYS: dict[str, Callable[[str], Any]] = {f.name: _PARSERS[f.type] for f in fields(FaultConfig)}
RUN_SET_KEYS = (*RUN_KEYS, *(FAULT_PREFIX + k for k in FAULT_KEYS))


def _default(cls, name: str) -> Any:
    field = next(f for f in fields(cls) if f.name == name)
    return None if field.default is MISSING else field.default


def _shown(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, tuple):
        return ",".join(map(str, value)) or "none"
    return "none" if value is None else str(value)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _fault_default(name: str) -> str:
    preset = _default(RunConfig, "faults")
    return f"the --faults preset's ({preset}: {_shown(getattr(FaultConfig.preset(preset), name))})"


FAULT_HELP = {
    "loss_prob": "Bernoulli drop probability per memory message (without --burst)",
    "burst": "Gilbert-Elliott bursty loss instead of Bernoulli loss",
    "ge_p_good_bad": "--burst: per-step probability of the good -> bad transition",
    "ge_p_bad_good": "--burst: per-step probability of the bad -> good transition",
    "ge_loss_good": "--burst: drop probability in the good state",
    "ge_loss_bad": "--burst: drop probability in the bad state",
    "delay_steps": "fixed delay of every memory message, model steps (0-50)",
    "jitter_prob": "probability that a message gets one more step of delay (may reorder)",
    "async_updates": "asynchronous updates: a phase per robot orders memory visibility, steps may be skipped",
    "skip_prob": "probability that a robot skips its model step (needs asynchronous updates)",
}

FAULT_OFF_HELP = {"burst": "Bernoulli loss (turns --burst off)",
                  "async_updates": "synchronous updates (turns --async-updates off)"}


class RunParser(OneLineParser):
    """The `swarm-run` parser; ``--help`` also estimates the size of ``--record full``'s
    predictions (computed only then: it needs the default agent's widths, which import torch)."""

    def format_help(self) -> str:
        from swarm_runtime.stats import prediction_record_bytes

        for action in self._actions:
            if "--record" in action.option_strings and "{estimate}" in (action.help or ""):
                cfg = RunConfig(wire=WireSpec.default())
                per_step = prediction_record_bytes(cfg) / (cfg.episodes * cfg.steps * cfg.robots)
                action.help = action.help.replace("{estimate}", f"{per_step / 1e3:.1f} kB per robot and model step, "
                                                  f"{prediction_record_bytes(cfg) / 1e6:.0f} MB at the defaults")
        return super().format_help()


def build_parser() -> argparse.ArgumentParser:
    """The `swarm-run` command line: ``--set`` for every RunConfig / FaultConfig field, the
    explicit flags as its aliases (both collect ``Assignment`` s in ``args.overrides``)."""
    # The registries import scipy (~0.5 s): here, inside main's Ctrl-C handling, not at import.
    from physics_server.graphs import GRAPHS
    from physics_server.tasks import TASK_NAMES
    from physics_server.worlds import DEFAULT_WORLD, WORLDS

    d = lambda name: _shown(_default(RunConfig, name))  # noqa: E731 (the help's default of a field)
    p = RunParser(prog=PROG, description="Run a CS-JEPA swarm on the Zenoh bus: a router, a physics server "
                  "and one process per robot; prints a summary (defined in docs/runtime.md, \"Summary\").")
    add_alias(p, "--robots", key="robots", type=int, metavar="N", default_text=d("robots"),
              help=f"swarm size (at most {MAX_ROBOTS}; each graph has its own minimum: "
                   + ", ".join(f"{g} {GRAPHS[g].min_robots}" for g in sorted(GRAPHS)) + ")")
    add_alias(p, "--faults", key="faults", choices=FAULT_PRESETS, default_text=d("faults"),
              help="message fault preset (docs/runtime.md, \"Faults\"); the fault flags below override it")
    add_alias(p, "--controller", key="controller", choices=CONTROLLER_NAMES, default_text=DEFAULT_CONTROLLER,
              help="the robots' controller (with --agent alone: the file's): nominal = the flocking law with "
                   "fixed gains; cs-jepa / future-recon = each robot plans on its own memory with that "
                   "method's planner (docs/runtime_planning.md)")
    add_alias(p, "--clock", key="clock", choices=CLOCKS, default_text=d("clock"),
              help="lockstep: the server waits for every robot; realtime: 0.1 s model steps paced to the wall clock")
    add_alias(p, "--episodes", key="episodes", type=int, metavar="K", default_text=d("episodes"),
              help="episodes to run")
    add_alias(p, "--steps", key="steps", type=int, metavar="T", default_text=d("steps"),
              help="model steps per episode (0.1 s each)")
    add_alias(p, "--seed", key="seed", type=int, metavar="S", default_text=d("seed"),
              help="seed of the world, the faults and (without --agent) the agent's random init")
    add_alias(p, "--task", key="task", choices=TASK_NAMES, default_text=d("task"),
              help="collective task (physics_server.tasks)")
    add_alias(p, "--graph", key="graph", choices=sorted(GRAPHS), default_text=d("graph"),
              help="communication graph (physics_server.graphs)")
    add_alias(p, "--world", key="world", choices=sorted(WORLDS),
              default_text=f"a planner's own world, else {DEFAULT_WORLD}",
              help="the world the engine flies (its speed scale and start layout, docs/worlds.md)")
    add_alias(p, "--gui", key=lambda _: ("gui", True), nargs=0, shown="gui=true", default_text="off",
              help="open PyBullet's window in the server (needs a display)")
    add_alias(p, "--agent", key=lambda path: ("agent", path), type=str, metavar="PATH", shown="agent=PATH",
              default_text="a random init from --seed (nominal), the shipped model of the method (planners)",
              help="nominal: the deploy checkpoint the robots fly; cs-jepa / future-recon: a folder holding "
                   "planner.pt (swarm-train planner ... --out DIR); without --controller a planner flies its "
                   "own method and a deploy checkpoint the nominal law")
    add_alias(p, "--port", key="port", type=int, metavar="P", default_text="a free one", help="router port")
    add_alias(p, "--deadline", key="step_deadline_s", type=float, metavar="SEC", default_text=d("step_deadline_s"),
              help="lockstep: wait per model step for a robot's command or memories, seconds")
    add_alias(p, "--command-deadline", key="command_deadline_s", type=float, metavar="SEC",
              default_text=d("command_deadline_s"),
              help="realtime: commands are due this long after each model-step boundary, seconds")
    add_alias(p, "--startup-timeout", key="startup_timeout_s", type=float, metavar="SEC",
              default_text=d("startup_timeout_s"),
              help="how long the server waits for the robots to come up, seconds (later ones join next episode)")
    add_alias(p, "--absent", key=lambda ids: ("absent", tuple(ids)), type=int, nargs="*", metavar="ID",
              shown="absent=ID,ID", default_text="none", help="fault injection: robot ids that are never started")
    add_alias(p, "--record", key="record", choices=RECORD_MODES, default_text=d("record"),
              help="what the run folder keeps: " + "; ".join(f"{k} = {v}" for k, v in RECORD_MODES.items())
                   + " (full's predictions.msgpack: about {estimate})")
    add_alias(p, "--no-bus-auth", key=lambda _: ("bus_auth", False), nargs=0, shown="bus_auth=false",
              default_text="bus authentication on",
              help="no bus credentials or access control (only to measure their cost: anyone on the host "
                   "can then publish on the run's bus)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help=f"run folder, new or empty (default: {RUNS_FOLDER}/<run id>)")
    v = p.add_argument_group("live view in Foxglove (docs/runtime.md, \"Watching and replaying\")")
    v.add_argument("--view", action="store_true",
                   help="serve the run as it happens to the Foxglove app over a WebSocket on 127.0.0.1 "
                        "(prints the ws:// URL to open)")
    v.add_argument("--view-port", type=int, default=None, metavar="P",
                   help="--view: the WebSocket's port (default: a free one)")
    v.add_argument("--view-save", type=Path, default=None, metavar="FILE",
                   help="write the live view to this .mcap file as the run goes (default: none)")
    add_verbosity_flags(p)
    add_set_option(p, what="a run config field: " + ", ".join(RUN_SET_KEYS), example="fault.loss_prob=0.3")
    g = p.add_argument_group("fault parameters (override the --faults preset; aliases of --set fault.NAME=...)")
    for f in fields(FaultConfig):
        key = FAULT_PREFIX + f.name
        if f.type == "bool":
            add_alias(g, _flag(f.name), key=lambda _, k=key: (k, True), nargs=0, shown=f"{key}=true",
                      default_text=_fault_default(f.name), help=FAULT_HELP[f.name])
            add_alias(g, "--no-" + f.name.replace("_", "-"), key=lambda _, k=key: (k, False), nargs=0,
                      shown=f"{key}=false", default_text=_fault_default(f.name), help=FAULT_OFF_HELP[f.name])
        else:
            add_alias(g, _flag(f.name), key=key, type=int if f.type == "int" else float, metavar="X",
                      default_text=_fault_default(f.name), help=FAULT_HELP[f.name])
    p.set_defaults(overrides=[])  # every alias's default too: the first action's would be None
    return p


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """Apply the assignments (``--set`` and its aliases, in order) to RunConfig's defaults; a
    one-line ValueError on an unknown key, a bad value or a bad combination."""
    run: dict[str, Any] = {}
    fault_items: dict[str, Assignment] = {}  # the last assignment of each fault field
    for item in args.overrides:
        if item.key in RUN_KEYS:
            run[item.key] = item.parsed(RUN_KEYS[item.key])
        elif item.key.startswith(FAULT_PREFIX) and item.key[len(FAULT_PREFIX):] in FAULT_KEYS:
            name = item.key[len(FAULT_PREFIX):]
            fault_items[name] = item._replace(value=item.parsed(FAULT_KEYS[name]))
        else:
            raise ValueError(f"--set: unknown run config key {item.key!r} (known: {', '.join(RUN_SET_KEYS)})")
    faults = run.get("faults", _default(RunConfig, "faults"))
    overrides = {name: item.value for name, item in fault_items.items()}
    fault = FaultConfig.from_dict({**vars(FaultConfig.preset(faults)), **overrides})
    _check_loss_flags(fault_items, fault)
    _check_robots_for_graph(run.get("robots", _default(RunConfig, "robots")),
                            run.get("graph", _default(RunConfig, "graph")))
    run_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}"
    run.setdefault("controller", DEFAULT_CONTROLLER)  # the shipped planner; RunConfig's own default is the law
    return RunConfig(**run, fault=fault, run_id=run_id, wire=WireSpec.default())


def _given(item: Assignment) -> str:
    """How the user set a fault field: its flag, or ``--set fault.NAME``."""
    return f"--set {item.key}" if item.raw else item.flag


def _check_loss_flags(items: dict[str, Assignment], fault: FaultConfig) -> None:
    """A loss parameter of the model that is not in use would be ignored in silence: refuse it."""
    bursty = [items[name] for name in FAULT_KEYS if name.startswith("ge_") and name in items]  # field order
    if fault.burst and "loss_prob" in items:
        raise ValueError(f"{_given(items['loss_prob'])} has no effect with --burst (Gilbert-Elliott loss); "
                         "set --ge-loss-good / --ge-loss-bad instead")
    if not fault.burst and bursty:
        raise ValueError(f"{' '.join(_given(i) for i in bursty)} only apply with --burst (Gilbert-Elliott loss)")


def _check_robots_for_graph(robots: int, graph: str) -> None:
    """The swarm size the chosen graph can be built for, before anything starts."""
    from physics_server.graphs import get_graph

    fewest = get_graph(graph).min_robots  # an unknown graph -> ValueError listing the known ones
    if isinstance(robots, int) and not fewest <= robots <= MAX_ROBOTS:
        raise ValueError(f"--robots {robots} must lie in [{fewest}, {MAX_ROBOTS}] with --graph {graph} "
                         f"(the {graph} graph needs at least {fewest} robots)")
