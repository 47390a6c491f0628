"""The messages of the Foxglove channels (mcap_schemas.CHANNELS), one frame or model step at a time.

Both the export of a finished run (mcap_export.py) and the live view of a running one
(live_view.py) build their messages here, so a file of either kind looks the same in Foxglove.
Inputs are in the record's units (positions in arena sides, velocities in model units); messages
are in metres, metres per second and seconds of simulation. Log times are the simulation clock:
frame f of episode e at ``frame_log_time_ns(e, f, steps)``.
"""

from __future__ import annotations

import json
from typing import Iterator

import numpy as np

from physics_server.collective import QUANTITY_NAMES
from physics_server.units import ARENA_SIDE_M, DT
from physics_server.worlds import DEFAULT_WORLD, get_world
from swarm_runtime.mcap_schemas import FRAME_ID

MODEL_STEP_NS = round(DT * 1e9)
DECIMALS = 5  # metres and metres per second: 10 micrometres, far below what the physics resolves
ROBOT_MARKER_DIAMETER_M = 0.25  # a Crazyflie is ~0.1 m across: drawn larger to be seen in the arena
VELOCITY_ARROW_S = 1.0  # a velocity arrow is as long as the robot flies in this time
ARROW_SHAFT_DIAMETER_M, ARROW_HEAD_M = 0.03, 0.08  # head: length and diameter
LINK_THICKNESS_M, ARENA_OUTLINE_M = 0.02, 0.05
DEAD_COLOUR = {"r": 0.5, "g": 0.5, "b": 0.5, "a": 0.4}
LINK_COLOUR = {"r": 0.6, "g": 0.6, "b": 0.6, "a": 0.8}
ARENA_COLOUR = {"r": 0.2, "g": 0.2, "b": 0.2, "a": 1.0}
LINE_LIST, LINE_LOOP = 2, 1  # foxglove.LinePrimitive types
IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def frame_log_time_ns(episode: int, frame: int, steps: int) -> int:
    """Log time of frame ``frame`` of episode ``episode`` in a run of ``steps`` model steps per
    episode: each episode (steps + 1 frames) starts one model step after the previous one's last."""
    return (episode * (steps + 2) + frame) * MODEL_STEP_NS


def robot_colours(n: int) -> list[dict]:
    """Robot i's colour, as in the replay picture (viridis over the robot ids)."""
    from matplotlib import colormaps

    return [_colour(c) for c in colormaps["viridis"](np.linspace(0, 1, n))]


def run_metadata(cfg, *, episodes: int, frames: int) -> dict[str, str]:
    """The ``run`` metadata record of a file holding ``episodes`` episodes, ``frames`` frames of the
    run with RunConfig ``cfg``: what the run was, and how to read the file's times and units."""
    from swarm_runtime.replay import describe_faults

    return {"run_id": cfg.run_id, "robots": str(cfg.robots), "episodes_saved": str(episodes),
            "frames": str(frames), "steps_per_episode": str(cfg.steps),
            "faults": describe_faults(cfg), "clock": cfg.clock, "controller": cfg.controller, "task": cfg.task,
            "graph": cfg.graph, "seed": str(cfg.seed), "model_step_s": str(DT), "frame_id": FRAME_ID,
            "units": "metres, metres per second, seconds of simulation",
            "config": json.dumps(cfg.to_dict(), sort_keys=True)}


_MPS_PER_UNIT = get_world(DEFAULT_WORLD).v_ref * ARENA_SIDE_M  # the engine's default speed scale


def active_links(adjacency: np.ndarray, active: np.ndarray) -> np.ndarray:
    """[L, 2] robot pairs (a < b) linked in ``adjacency`` [N, N] with both ends ``active`` [N]."""
    return np.argwhere(np.triu(adjacency & active[:, None] & active[None, :], k=1))


def frame_messages(episode: int, frame: int, t_ns: int, *, positions: np.ndarray, altitude_m: np.ndarray,
                   velocities: np.ndarray, active: np.ndarray, links: np.ndarray, utility: float,
                   quantities: np.ndarray, colours: list[dict]) -> Iterator[tuple[str, dict]]:
    """(topic, message) of one frame on every frame channel. positions [N, 2] in arena sides,
    altitude_m [N], velocities [N, 2] in model units, active [N] bool, links [L, 2] (active_links),
    quantities [10] (order QUANTITY_NAMES); the arena's outline is drawn on an episode's frame 0."""
    n = active.shape[0]
    # float64 before rounding: a rounded float32 prints as its binary value (3.1234500408...).
    pos = np.round(np.asarray(positions, dtype=np.float64) * ARENA_SIDE_M, DECIMALS)  # [N, 2] m
    alt = np.round(np.asarray(altitude_m, dtype=np.float64), DECIMALS)  # [N] m
    vel = np.round(np.asarray(velocities, dtype=np.float64) * _MPS_PER_UNIT, DECIMALS)  # [N, 2] m/s
    head = {"timestamp": _stamp(t_ns), "episode": episode, "frame": frame, "sim_time_s": round(frame * DT, 6)}
    poses = [_pose(pos[i], alt[i], vel[i]) for i in range(n)]
    yield "/robots/positions", {"timestamp": head["timestamp"], "frame_id": FRAME_ID, "poses": poses}
    yield "/robots/velocities", {**head, "robots": [
        {"robot": i, "active": bool(active[i]), "vx_mps": float(vel[i, 0]), "vy_mps": float(vel[i, 1]),
         "speed_mps": round(float(np.hypot(*vel[i])), DECIMALS)} for i in range(n)]}
    yield "/links", {**head, "links": [{"a": int(a), "b": int(b)} for a, b in links],
                     "degree": np.bincount(np.asarray(links, dtype=np.int64).ravel(), minlength=n).tolist()}
    yield "/swarm", {**head, "utility": float(utility), "alive": int(active.sum()),
                     "quantities": dict(zip(QUANTITY_NAMES, map(float, quantities)))}
    yield "/scene", _scene(head["timestamp"], poses, vel, active, links, colours, arena=frame == 0)


def predictions_message(episode: int, step: int, t_ns: int, *, predicted: np.ndarray, counted: np.ndarray,
                        z_hat: np.ndarray, neighbours: list[list[int]], used: list[list[int]],
                        with_z_hat: bool) -> dict:
    """The /predictions message of one model step. predicted [N] bool: the robots that predicted;
    counted [N] bool: those of them active (the dispersion is over these); z_hat [N, horizons, *token
    shape] (rows of robots that did not predict are ignored); neighbours / used: per robot the ids
    the server reported and those whose memory it used; ``with_z_hat`` adds each whole prediction."""
    n = predicted.shape[0]
    z = z_hat[:, -1].reshape(n, -1)  # [N, tokens * token_width]: Z_hat(t+4)
    deviation = np.full(n, np.nan)
    if counted.sum() >= 2:
        deviation[counted] = ((z[counted] - z[counted].mean(axis=0)) ** 2).mean(axis=1)
    robots = []
    for i in np.flatnonzero(predicted):
        entry = {"robot": int(i), "active": bool(counted[i]), "deviation": _number(deviation[i]),
                 "neighbours": [int(k) for k in neighbours[i]], "used": [int(k) for k in used[i]]}
        if with_z_hat:
            entry["z_hat"] = z_hat[i].ravel().tolist()
        robots.append(entry)
    return {"timestamp": _stamp(t_ns), "episode": episode, "step": step, "sim_time_s": round(step * DT, 6),
            "dispersion": _number(np.mean(deviation[counted]) if counted.sum() >= 2 else np.nan),
            "z_shape": list(z_hat.shape[1:]), "robots": robots}


def _scene(stamp: dict, poses: list[dict], vel: np.ndarray, active: np.ndarray, links: np.ndarray,
           colours: list[dict], *, arena: bool) -> dict:
    """The /scene SceneUpdate of one frame: a sphere and a velocity arrow per robot, the links, and
    the arena's outline on an episode's first frame."""
    entities = []
    for i, pose in enumerate(poses):
        speed = float(np.hypot(*vel[i]))
        arrows = [{"pose": pose, "shaft_length": speed * VELOCITY_ARROW_S, "shaft_diameter": ARROW_SHAFT_DIAMETER_M,
                   "head_length": ARROW_HEAD_M, "head_diameter": ARROW_HEAD_M, "color": colours[i]}] if active[i] and speed > 0 else []
        size = {"x": ROBOT_MARKER_DIAMETER_M, "y": ROBOT_MARKER_DIAMETER_M, "z": ROBOT_MARKER_DIAMETER_M}
        spheres = [{"pose": pose, "size": size, "color": colours[i] if active[i] else DEAD_COLOUR}]
        entities.append(_entity(stamp, f"robot {i}", spheres=spheres, arrows=arrows,
                                metadata=[{"key": "robot", "value": str(i)},
                                          {"key": "active", "value": str(bool(active[i])).lower()}]))
    points = [poses[int(k)]["position"] for k in np.asarray(links).ravel()]  # consecutive pairs: one segment per link
    entities.append(_entity(stamp, "links", lines=[_line(LINE_LIST, points, LINK_COLOUR, LINK_THICKNESS_M)]))
    if arena:
        corners = [{"x": x, "y": y, "z": 0.0} for x, y in ((0, 0), (ARENA_SIDE_M, 0), (ARENA_SIDE_M, ARENA_SIDE_M),
                                                            (0, ARENA_SIDE_M))]
        entities.append(_entity(stamp, "arena", lines=[_line(LINE_LOOP, corners, ARENA_COLOUR, ARENA_OUTLINE_M)]))
    return {"deletions": [], "entities": entities}


def _entity(stamp: dict, entity_id: str, *, metadata=(), **primitives) -> dict:
    entity = {"timestamp": stamp, "frame_id": FRAME_ID, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
              "frame_locked": False, "metadata": list(metadata)}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        entity[kind] = primitives.get(kind, [])
    return entity


def _line(kind: int, points: list[dict], colour: dict, thickness_m: float) -> dict:
    return {"type": kind, "pose": IDENTITY_POSE, "thickness": thickness_m, "scale_invariant": False,
            "points": points, "color": colour, "colors": [], "indices": []}


def _pose(xy: np.ndarray, z: float, v: np.ndarray) -> dict:
    """A robot's pose: position in metres, heading (about z) along its velocity (none when still)."""
    yaw = float(np.arctan2(v[1], v[0])) if np.any(v) else 0.0
    return {"position": {"x": float(xy[0]), "y": float(xy[1]), "z": float(z)},
            "orientation": {"x": 0.0, "y": 0.0, "z": round(float(np.sin(yaw / 2)), 6), "w": round(float(np.cos(yaw / 2)), 6)}}


def _stamp(t_ns: int) -> dict:
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _colour(rgba) -> dict:
    return {"r": float(rgba[0]), "g": float(rgba[1]), "b": float(rgba[2]), "a": float(rgba[3])}


def _number(value) -> float | None:
    """A JSON number, or null for NaN (JSON has no NaN)."""
    value = float(value)
    return None if np.isnan(value) else value
