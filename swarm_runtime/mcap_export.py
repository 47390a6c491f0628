"""Export a `swarm-run` record to MCAP for Foxglove: ``python -m swarm_runtime.replay RUN --out run.mcap``.

Every saved episode, one message per frame on each frame channel (mcap_schemas.CHANNELS: robot
positions, velocities, communication links, swarm metrics, a 3-D scene) and one per model step with
predictions; the run's config as the ``run`` metadata record. Log times are the simulation clock:
frame f of an episode at f model steps (0.1 s each) after its first frame, and each episode starts
one model step after the previous one's last frame, so that one file plays the episodes in order.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import IO, Iterator

import numpy as np

from physics_server.collective import QUANTITY_NAMES
from physics_server.units import ARENA_SIDE_M, DT, speed_to_mps
from swarm_common.atomic import atomic_write
from swarm_runtime.mcap_schemas import CHANNELS, FRAME_ID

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


def export_mcap(run_dir: str | Path, out: str | Path, *, z_hat: bool = False) -> Path:
    """Write the record in ``run_dir`` to ``out`` (an .mcap file, written atomically) and return its
    path; ``z_hat`` also puts each robot's whole prediction on /predictions. An unreadable record,
    one without a saved episode or an ``out`` that is a folder -> one-line ValueError."""
    from swarm_runtime.record import load_record
    from swarm_runtime.replay import checked_out_path

    out = checked_out_path(Path(out), ".mcap")
    rec = load_record(run_dir)
    if not rec.episodes:
        why = "".join(f"; {name}: {reason}" for name, reason in rec.skipped_files.items())
        raise ValueError(f"{run_dir} holds no saved episode{why}")
    atomic_write(out, lambda handle: write_mcap(rec, handle, z_hat=z_hat))
    return out


def write_mcap(rec, stream: IO[bytes], *, z_hat: bool = False) -> None:
    """Write the MCAP file of ``rec`` (a RunRecord) to the binary ``stream``."""
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import CompressionType, Writer

    writer = Writer(stream, compression=CompressionType.ZSTD)
    writer.start(profile="", library="csjepa-swarm mcap_export")
    writer.add_metadata("run", run_metadata(rec))
    channel_ids: dict[str, int] = {}
    sequence: Counter = Counter()
    for topic, log_time_ns, message in record_messages(rec, z_hat=z_hat):
        if topic not in channel_ids:  # a channel appears with its first message
            channel = CHANNELS[topic]
            schema_id = writer.register_schema(channel.schema_name, SchemaEncoding.JSONSchema, channel.schema_bytes())
            channel_ids[topic] = writer.register_channel(topic, MessageEncoding.JSON, schema_id)
        data = json.dumps(message, allow_nan=False, separators=(",", ":")).encode()
        writer.add_message(channel_ids[topic], log_time=log_time_ns, data=data, publish_time=log_time_ns,
                           sequence=sequence[topic])
        sequence[topic] += 1
    writer.finish()


def run_metadata(rec) -> dict[str, str]:
    """The ``run`` metadata record: what the run was, and how to read the file's times and units."""
    from swarm_runtime.replay import describe_faults

    cfg = rec.config
    return {"run_id": cfg.run_id, "robots": str(cfg.robots), "episodes_saved": str(len(rec.episodes)),
            "frames": str(sum(ep["positions"].shape[0] for ep in rec.episodes)), "steps_per_episode": str(cfg.steps),
            "faults": describe_faults(cfg), "clock": cfg.clock, "controller": cfg.controller, "task": cfg.task,
            "graph": cfg.graph, "seed": str(cfg.seed), "model_step_s": str(DT), "frame_id": FRAME_ID,
            "units": "metres, metres per second, seconds of simulation",
            "config": json.dumps(cfg.to_dict(), sort_keys=True)}


def record_messages(rec, *, z_hat: bool = False) -> Iterator[tuple[str, int, dict]]:
    """(topic, log time in ns, message) of every saved episode, in log-time order."""
    from matplotlib import colormaps

    n = rec.config.robots
    colours = [_colour(c) for c in colormaps["viridis"](np.linspace(0, 1, n))]  # as the replay picture
    start_frame = 0
    for e, ep in enumerate(rec.episodes):
        # float64 before rounding: a rounded float32 prints as its binary value (3.1234500408...).
        pos = np.round(ep["positions"].astype(np.float64) * ARENA_SIDE_M, DECIMALS)  # [T+1, N, 2] m
        alt = np.round(ep["altitude_m"].astype(np.float64), DECIMALS)  # [T+1, N] m
        vel = np.round(ep["velocities"].astype(np.float64) * speed_to_mps(1.0), DECIMALS)  # [T+1, N, 2] m/s
        frames = pos.shape[0]
        for f in range(frames):
            t_ns = (start_frame + f) * MODEL_STEP_NS
            head = {"timestamp": _stamp(t_ns), "episode": e, "frame": f, "sim_time_s": round(f * DT, 6)}
            active = ep["active"][f]  # [N]
            links = np.argwhere(np.triu(ep["adjacency"][f] & active[:, None] & active[None, :], k=1))  # [L, 2]
            poses = [_pose(pos[f, i], alt[f, i], vel[f, i]) for i in range(n)]
            yield "/robots/positions", t_ns, {"timestamp": head["timestamp"], "frame_id": FRAME_ID, "poses": poses}
            yield "/robots/velocities", t_ns, {**head, "robots": [
                {"robot": i, "active": bool(active[i]), "vx_mps": float(vel[f, i, 0]), "vy_mps": float(vel[f, i, 1]),
                 "speed_mps": round(float(np.hypot(*vel[f, i])), DECIMALS)} for i in range(n)]}
            yield "/links", t_ns, {**head, "links": [{"a": int(a), "b": int(b)} for a, b in links],
                                   "degree": np.bincount(links.ravel(), minlength=n).tolist()}
            yield "/swarm", t_ns, {**head, "utility": float(ep["utility"][f]), "alive": int(active.sum()),
                                   "quantities": dict(zip(QUANTITY_NAMES, map(float, ep["quantities"][f])))}
            yield "/scene", t_ns, _scene(head["timestamp"], poses, vel[f], active, links, colours, arena=f == 0)
            if f < rec.z_hat.shape[1] and rec.predicted[e, f].any():
                yield "/predictions", t_ns, _predictions(rec, e, f, head, z_hat)
        start_frame += frames + 1  # the next episode's frame 0 one model step after this one's last


def _predictions(rec, e: int, s: int, head: dict, with_z_hat: bool) -> dict:
    """The /predictions message of episode ``e``, model step ``s``."""
    predicted = rec.predicted[e, s]  # [N]
    counted = rec.predicted_active[e, s]  # [N]: the robots the dispersion is over
    z = rec.z_hat[e, s, :, -1].reshape(predicted.shape[0], -1)  # [N, tokens * token_width]: Z_hat(t+4)
    deviation = np.full(predicted.shape[0], np.nan)
    if counted.sum() >= 2:
        deviation[counted] = ((z[counted] - z[counted].mean(axis=0)) ** 2).mean(axis=1)
    robots = []
    for i in np.flatnonzero(predicted):
        entry = {"robot": int(i), "active": bool(counted[i]), "deviation": _number(deviation[i]),
                 "neighbours": np.flatnonzero(rec.pred_adjacency[e, s, i]).tolist(),
                 "used": np.flatnonzero(rec.pred_used[e, s, i]).tolist()}
        if with_z_hat:
            entry["z_hat"] = rec.z_hat[e, s, i].ravel().tolist()
        robots.append(entry)
    return {"timestamp": head["timestamp"], "episode": e, "step": s, "sim_time_s": head["sim_time_s"],
            "dispersion": _number(np.mean(deviation[counted]) if counted.sum() >= 2 else np.nan),
            "z_shape": list(rec.z_hat.shape[3:]), "robots": robots}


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
    points = [poses[int(k)]["position"] for k in links.ravel()]  # consecutive pairs: one segment per link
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
