"""Physical units of the 2-D point-mass world and how they map to the normalised frame.

Positions are normalised by the arena side, so the arena is the unit square [0, 1]^2.
Velocities are normalised by ``V_REF`` (arena units per second), so the nominal cruise speed
is 1.0 and every |v| stays O(1). The model step is ``DT`` seconds.

Physical reading (used by the Crazyflie world and by anyone converting back to SI):
- arena side 10 m; a normalised distance of 0.01 is 10 cm;
- one normalised velocity unit is ``V_REF`` = 0.03 arena/s = 0.30 m/s (cruise speed);
- the speed limit ``V_MAX`` = 2.0 normalised units = 0.60 m/s;
- a 200-step episode lasts 20 s, so a swarm cruising at 1.0 crosses 0.6 of the arena.
"""

from __future__ import annotations

ARENA_SIDE_M: float = 10.0
"""Physical side length of the square arena, metres."""

V_REF: float = 0.03
"""Arena units per second that correspond to one normalised velocity unit (0.30 m/s)."""

V_MAX: float = 2.0
"""Speed limit in normalised velocity units (0.60 m/s)."""

DT: float = 0.1
"""Model step, seconds."""

EPISODE_STEPS: int = 200
"""Frames per episode (20 s)."""


def metres_to_normalised(x_m: float) -> float:
    """Convert a length in metres to normalised arena units."""
    return x_m / ARENA_SIDE_M


def normalised_to_metres(x: float) -> float:
    """Convert a normalised arena length to metres."""
    return x * ARENA_SIDE_M


def speed_to_mps(v: float) -> float:
    """Convert a normalised speed to metres per second."""
    return v * V_REF * ARENA_SIDE_M


def mps_to_speed(v_mps: float) -> float:
    """Convert metres per second to a normalised speed."""
    return v_mps / (V_REF * ARENA_SIDE_M)
