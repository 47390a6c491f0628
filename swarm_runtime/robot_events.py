"""What a robot process's main thread reacts to: one small event class per kind.

Zenoh callback threads put ``StateReceived``, ``ControlReceived``, ``RobotToken``, ``ServerToken``
and ``MemoryFiled`` on the robot's event queue; a lockstep wait sets ``ThinkLater`` and
``NewEpisodeState`` aside in its backlog (``RobotNode._wait_for_expected``). The robot dispatches
on the event's type.
"""

from __future__ import annotations

from dataclasses import dataclass

from swarm_runtime import codec


@dataclass(frozen=True, slots=True)
class StateReceived:
    """A state message on ``state/<me>``, not yet decoded."""

    payload: bytes


@dataclass(frozen=True, slots=True)
class ControlReceived:
    """A message on the run's control key (JSON: the server's wait heartbeat or its stop)."""

    payload: bytes


@dataclass(frozen=True, slots=True)
class RobotToken:
    """A robot's liveliness token appeared or went away; ``robot``: the id its key names (None: not
    the canonical key of a robot)."""

    robot: int | None
    gone: bool


@dataclass(frozen=True, slots=True)
class ServerToken:
    """The server's liveliness token appeared or went away."""

    gone: bool


@dataclass(frozen=True, slots=True)
class MemoryFiled:
    """A memory was filed (by the callback thread) while the main thread waited for one."""


MEMORY_FILED = MemoryFiled()
"""The one ``MemoryFiled`` event (it carries nothing; no allocation per memory)."""


@dataclass(frozen=True, slots=True)
class ThinkLater:
    """A state of the current episode acted on during a lockstep wait; its agent step comes next."""

    state: codec.State


@dataclass(frozen=True, slots=True)
class NewEpisodeState:
    """A state of a new episode decoded during a lockstep wait; everything of it comes next."""

    state: codec.State


RobotEvent = (StateReceived | ControlReceived | RobotToken | ServerToken | MemoryFiled | ThinkLater
              | NewEpisodeState)
