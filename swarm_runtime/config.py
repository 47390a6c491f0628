"""Typed configuration of the distributed runtime (`swarm-run`).

Two dataclasses: ``FaultConfig`` (the message fault model, presets ``clean | loss | delay |
combined``, every parameter overridable) and ``RunConfig`` (everything a run needs, with the
``WireSpec`` of its messages). Both are frozen, round-trip through plain dicts (the resolved config
is written into the run record) and reject unknown keys.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

from physics_server.units import DT
from swarm_common.strict_keys import checked_fields
from swarm_runtime.controllers import CONTROLLER_NAMES
from swarm_runtime.wire_spec import WireSpec

FAULT_PRESET_PARAMETERS: dict[str, dict[str, object]] = {
    "clean": {},
    "loss": {"loss_prob": 0.2},  # 20 % Bernoulli
    "delay": {"delay_steps": 1, "jitter_prob": 0.5},  # 1 step + jitter
    "combined": {"loss_prob": 0.2, "delay_steps": 1, "jitter_prob": 0.5, "async_updates": True, "skip_prob": 0.05},
}
"""Registry of ``--faults`` presets: name -> the ``FaultConfig`` fields it sets (others keep their
defaults). Add a preset: one entry here, its description in docs/runtime.md ("Faults") and a
row in ``tests/test_registries.py``'s ``DOC_PRESETS`` (docs/extending.md)."""
FAULT_PRESETS = tuple(FAULT_PRESET_PARAMETERS)
CLOCKS = ("lockstep", "realtime")
MAX_EPISODES = 1000
MAX_STEPS = 100_000  # 10^4 s of simulated time per episode
MAX_RECORD_FLOATS = 2 * 2**30  # 8 GiB of float32 predictions when the record is loaded back
MAX_ROBOTS = 512
RECORD_MODES: dict[str, str] = {
    "full": "every file: episodes, robot and server stats, predictions.msgpack (replay needs it)",
    "summary": "the record without predictions.msgpack (recorded while the run lasts, for the summary, "
               "then deleted)",
    "none": "only config.json, summary.json and the router / server logs",
}
"""``--record`` modes: what the run folder keeps once the summary is written (docs/runtime.md, "Run record")."""


@dataclass(frozen=True)
class FaultConfig:
    """Message faults applied at the receiver, per directed link (docs/runtime.md, "Faults").

    loss_prob: Bernoulli drop probability per message (used when ``burst`` is False).
    burst: use Gilbert-Elliott bursty loss instead of Bernoulli loss.
    ge_p_good_bad / ge_p_bad_good: per-step transition probabilities good->bad, bad->good.
    ge_loss_good / ge_loss_bad: drop probability in the good / bad state.
    delay_steps: fixed delay in model steps added to every message.
    jitter_prob: probability that a message gets one extra step of delay (may reorder).
    async_updates: each robot has its own phase (a control tick inside the model period, drawn
        per robot and episode) that orders memory visibility (faults.py: a sender with an earlier
        phase is visible in the same step), and skips a step with ``skip_prob``.
    skip_prob: probability that a robot skips its model step (async only).
    """

    loss_prob: float = 0.0
    burst: bool = False
    ge_p_good_bad: float = 0.05
    ge_p_bad_good: float = 0.3
    ge_loss_good: float = 0.02
    ge_loss_bad: float = 0.7
    delay_steps: int = 0
    jitter_prob: float = 0.0
    async_updates: bool = False
    skip_prob: float = 0.0

    def __post_init__(self) -> None:
        for name in ("loss_prob", "ge_p_good_bad", "ge_p_bad_good", "ge_loss_good", "ge_loss_bad",
                     "jitter_prob", "skip_prob"):
            value = getattr(self, name)
            if not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"fault parameter {name}={value} must lie in [0, 1]")
        if self.skip_prob > 0 and not self.async_updates:
            raise ValueError(f"fault parameter skip_prob={self.skip_prob} needs asynchronous updates "
                             "(--async-updates, or --faults combined)")
        if int(self.delay_steps) < 0 or int(self.delay_steps) > 50:
            raise ValueError(f"fault parameter delay_steps={self.delay_steps} must lie in [0, 50]")

    @property
    def max_delay(self) -> int:
        """Largest delay (steps) any message can get."""
        return int(self.delay_steps) + (1 if self.jitter_prob > 0 else 0)

    @classmethod
    def preset(cls, name: str) -> "FaultConfig":
        """The named preset of ``FAULT_PRESET_PARAMETERS`` (clean, loss, delay, combined, ...)."""
        if name in FAULT_PRESET_PARAMETERS:
            return cls(**FAULT_PRESET_PARAMETERS[name])
        raise ValueError(f"unknown fault preset {name!r}; choose one of {', '.join(FAULT_PRESETS)}")

    @classmethod
    def from_dict(cls, values: dict) -> "FaultConfig":
        """Build from a mapping; unknown keys are an error."""
        return cls(**checked_fields(cls, values))


PRE_EPISODE_MIN_WAIT_S = 5.0  # the pre-episode round waits at least this long for the robots
SILENCE_MARGIN_S = 4.0  # beyond the server's longest wait, before a robot gives the server up


@dataclass(frozen=True)
class RunConfig:
    """Everything one `swarm-run` needs; defaults are the paper's closed-loop settings.

    steps: model steps per episode (0.1 s each); ticks_per_step: control ticks per model step
    (240 Hz physics, 40 Hz position/velocity PID inside the server -> 4; the robots' controller acts
    once per model step); step_deadline_s: lockstep wait for a robot's command
    or a receiver's expected memories; command_deadline_s: realtime, how long after a model-step
    boundary the robots' commands for that step are due (later ones are late, the previous command
    is kept; in (0, 0.1), half a model step by default); startup_timeout_s: how long the server waits for robots;
    absent: robot ids the launcher deliberately never starts (fault injection: a robot that never
    comes up is reported, not waited for); wire: the widths its messages carry (None: those of the
    default agent, ``WireSpec.default()``); bus_auth: per-run credentials and access control on the
    bus (False, ``--no-bus-auth``, only to measure their cost: anyone on the host can then publish);
    record: what the run folder keeps (``RECORD_MODES``).
    world: the named world (``physics_server.worlds``) whose speed scale and start-layout pitch
    the engine uses (a planner should fly the world its cohort was trained in).
    """

    robots: int = 16
    faults: str = "combined"
    fault: FaultConfig | None = None  # None: the ``faults`` preset's parameters
    controller: str = "nominal"  # a record without the field flew the law; swarm-run's default: DEFAULT_CONTROLLER
    clock: str = "lockstep"
    episodes: int = 1
    steps: int = 200
    seed: int = 0
    task: str = "flocking"
    graph: str = "small_world"
    world: str | None = None  # None: the engine's default world
    gui: bool = False
    agent: str | None = None
    port: int = 0
    run_id: str = ""
    ticks_per_step: int = 4
    step_deadline_s: float = 2.0
    command_deadline_s: float = 0.05
    startup_timeout_s: float = 30.0
    absent: tuple[int, ...] = ()
    wire: WireSpec | None = None
    bus_auth: bool = True
    record: str = "full"

    def __post_init__(self) -> None:
        if self.faults not in FAULT_PRESETS:
            raise ValueError(f"unknown fault preset {self.faults!r}; choose one of {', '.join(FAULT_PRESETS)}")
        if self.fault is None:  # the preset named, not some other default, when no parameters are given
            object.__setattr__(self, "fault", FaultConfig.preset(self.faults))
        if not isinstance(self.fault, FaultConfig):
            raise ValueError(f"fault must be a fault-parameter mapping, got {type(self.fault).__name__}")
        if not 2 <= self.robots <= MAX_ROBOTS:
            raise ValueError(f"--robots {self.robots} must lie in [2, {MAX_ROBOTS}]")
        if self.clock not in CLOCKS:
            raise ValueError(f"unknown clock {self.clock!r}; choose one of {', '.join(CLOCKS)}")
        if self.controller not in CONTROLLER_NAMES:
            raise ValueError(f"unknown controller {self.controller!r}; choose one of {', '.join(CONTROLLER_NAMES)}")
        from physics_server.graphs import get_graph  # the world's registries (they import scipy)
        from physics_server.tasks import get_task
        from physics_server.worlds import DEFAULT_WORLD, get_world

        get_task(self.task)  # unknown names -> ValueError listing the known ones
        get_graph(self.graph)
        if self.world is None:  # a record written before runs named their world: the default one
            object.__setattr__(self, "world", DEFAULT_WORLD)
        get_world(self.world)
        if self.wire is None:  # a record written before the spec was stored: the widths it was written with
            object.__setattr__(self, "wire", WireSpec.default())
        if not isinstance(self.wire, WireSpec):
            raise ValueError(f"wire must be a wire-spec mapping, got {type(self.wire).__name__}")
        # Upper bounds keep the run record loadable (load_record holds [E, T, N, *z_shape] floats).
        if not 1 <= self.episodes <= MAX_EPISODES:
            raise ValueError(f"--episodes {self.episodes} must lie in [1, {MAX_EPISODES}]")
        if not 1 <= self.steps <= MAX_STEPS:
            raise ValueError(f"--steps {self.steps} must lie in [1, {MAX_STEPS}] ({DT:g} s each)")
        record_floats = self.episodes * self.steps * self.robots * self.wire.z_size
        if record_floats > MAX_RECORD_FLOATS:
            raise ValueError(f"--episodes x --steps x --robots = {self.episodes} x {self.steps} x {self.robots} "
                             f"predictions would need {record_floats * 4 / 2**30:.1f} GiB to load back; "
                             f"the limit is {MAX_RECORD_FLOATS * 4 / 2**30:.0f} GiB (split it into several runs)")
        if not 0 <= self.seed < 2**63:
            raise ValueError(f"--seed {self.seed} must lie in [0, 2^63)")
        for flag, value in (("--deadline", self.step_deadline_s), ("--startup-timeout", self.startup_timeout_s)):
            if not (math.isfinite(value) and 0.0 < value <= 3600.0):
                raise ValueError(f"{flag} {value} must be a positive number of seconds (at most 3600)")
        if not 1 <= self.ticks_per_step <= 24:
            raise ValueError("ticks_per_step must lie in [1, 24]")
        if not (math.isfinite(self.command_deadline_s) and 0.0 < self.command_deadline_s < DT):
            raise ValueError(f"--command-deadline {self.command_deadline_s} must lie in (0, {DT:g}) s")
        object.__setattr__(self, "absent", tuple(int(i) for i in self.absent))
        if any(not 0 <= i < self.robots for i in self.absent):
            raise ValueError(f"--absent {list(self.absent)}: robot ids must lie in [0, {self.robots})")
        if self.record not in RECORD_MODES:
            raise ValueError(f"unknown --record {self.record!r}; choose one of {', '.join(RECORD_MODES)}")
        if not isinstance(self.bus_auth, bool):
            raise ValueError(f"bus_auth must be true or false, got {self.bus_auth!r}")
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--port {self.port} is not a TCP port")

    @property
    def pre_episode_wait_s(self) -> float:
        """How long the server's pre-episode round (step -1) waits for the robots' answers."""
        return max(self.step_deadline_s, PRE_EPISODE_MIN_WAIT_S)

    @property
    def server_silence_limit_s(self) -> float:
        """How long a robot that has heard the server waits for its next message before it leaves:
        the longest legitimate wait of the server (a lockstep step or a pre-episode round waiting for
        a slow robot) plus a margin, so that one stalled robot cannot make the others quit."""
        return max(self.step_deadline_s, self.pre_episode_wait_s) + SILENCE_MARGIN_S

    def to_dict(self) -> dict:
        """Plain, JSON-ready dict (the resolved config of the run record)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "RunConfig":
        """Inverse of ``to_dict``; unknown keys are an error."""
        values = checked_fields(cls, values)
        if isinstance(values.get("fault"), dict):
            values["fault"] = FaultConfig.from_dict(values["fault"])
        if isinstance(values.get("wire"), dict):
            values["wire"] = WireSpec.from_dict(values["wire"])
        return cls(**values)

    def with_(self, **changes) -> "RunConfig":
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

