"""The channels of a run in Foxglove: topic, JSON schema, what it carries. The export of a record
(mcap_export.py) and the live view of a run (live_view.py) write them, with the messages of
foxglove_messages.py.

Messages are JSON (MCAP message encoding ``json``) described by JSON Schemas (schema encoding
``jsonschema``). Where Foxglove has a well-known schema the channel uses it under its name
(``foxglove.PosesInFrame``, ``foxglove.SceneUpdate``: Foxglove's 3D panel draws them); the other
channels have named schemas of their own (``csjepa.*``). Lengths are metres, speeds metres per
second, times the simulation clock (``timestamp``: seconds and nanoseconds since the first frame of
the export).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from physics_server.collective import QUANTITY_NAMES

FRAME_ID = "arena"
"""The one coordinate frame: the arena's corner at the origin, x and y along its sides, z up (m)."""


def _object(title: str | None = None, **properties) -> dict:
    """A JSON Schema object whose ``properties`` are the keyword arguments."""
    schema = {"type": "object", "properties": properties}
    if title:
        schema["title"] = title
    return schema


def _array(items: dict) -> dict:
    return {"type": "array", "items": items}


_NUMBER = {"type": "number"}
_NULLABLE_NUMBER = {"type": ["number", "null"]}  # NaN on the record side (JSON has no NaN)
_INTEGER = {"type": "integer"}
_STRING = {"type": "string"}
_BOOLEAN = {"type": "boolean"}
_TIME = _object(sec={"type": "integer", "minimum": 0}, nsec={"type": "integer", "minimum": 0, "maximum": 999_999_999})
_VECTOR3 = _object(x=_NUMBER, y=_NUMBER, z=_NUMBER)
_QUATERNION = _object(x=_NUMBER, y=_NUMBER, z=_NUMBER, w=_NUMBER)
_POSE = _object(position=_VECTOR3, orientation=_QUATERNION)
_COLOR = _object(r=_NUMBER, g=_NUMBER, b=_NUMBER, a=_NUMBER)
_FRAME_OF_EPISODE = {"episode": _INTEGER, "frame": _INTEGER, "sim_time_s": _NUMBER}  # sim_time_s: in the episode

POSES_IN_FRAME = _object("foxglove.PosesInFrame", timestamp=_TIME, frame_id=_STRING, poses=_array(_POSE))
"""Robot i is pose i (position in metres; orientation: heading along its velocity)."""

SCENE_UPDATE = _object(
    "foxglove.SceneUpdate",
    deletions=_array(_object(timestamp=_TIME, type=_INTEGER, id=_STRING)),
    entities=_array(_object(
        timestamp=_TIME, frame_id=_STRING, id=_STRING,
        lifetime=_object(sec=_INTEGER, nsec=_INTEGER), frame_locked=_BOOLEAN,
        metadata=_array(_object(key=_STRING, value=_STRING)),
        spheres=_array(_object(pose=_POSE, size=_VECTOR3, color=_COLOR)),
        arrows=_array(_object(pose=_POSE, shaft_length=_NUMBER, shaft_diameter=_NUMBER, head_length=_NUMBER,
                              head_diameter=_NUMBER, color=_COLOR)),
        lines=_array(_object(type=_INTEGER, pose=_POSE, thickness=_NUMBER, scale_invariant=_BOOLEAN,
                             points=_array(_VECTOR3), color=_COLOR, colors=_array(_COLOR),
                             indices=_array(_INTEGER))),
        # Primitives the export does not draw, present (empty) as in every SceneEntity.
        **{kind: _array({"type": "object"}) for kind in ("cubes", "cylinders", "triangles", "texts", "models")},
    )),
)
"""Per frame: a sphere per robot (grey once it died), an arrow for its velocity (length: metres
flown in one second), the communication links as one line list; the arena's outline per episode."""

ROBOT_VELOCITIES = _object("csjepa.RobotVelocities", timestamp=_TIME, **_FRAME_OF_EPISODE, robots=_array(_object(
    robot=_INTEGER, active=_BOOLEAN, vx_mps=_NUMBER, vy_mps=_NUMBER, speed_mps=_NUMBER)))

COMMUNICATION_LINKS = _object("csjepa.CommunicationLinks", timestamp=_TIME, **_FRAME_OF_EPISODE,
                              links=_array(_object(a=_INTEGER, b=_INTEGER)),
                              degree=_array(_INTEGER))
"""The server's communication graph of the frame (undirected, a < b) and each robot's degree."""

SWARM_METRICS = _object("csjepa.SwarmMetrics", timestamp=_TIME, **_FRAME_OF_EPISODE, utility=_NUMBER,
                        alive=_INTEGER, quantities=_object(**{name: _NUMBER for name in QUANTITY_NAMES}))
"""Utility, robots alive and the collective quantities of the frame, by name, as the record holds
them (physics_server.collective: normalised, ranges in its table)."""

PREDICTIONS = _object("csjepa.Predictions", timestamp=_TIME, episode=_INTEGER, step=_INTEGER, sim_time_s=_NUMBER,
                      dispersion=_NULLABLE_NUMBER, z_shape=_array(_INTEGER), robots=_array(_object(
                          robot=_INTEGER, active=_BOOLEAN, deviation=_NULLABLE_NUMBER,
                          neighbours=_array(_INTEGER), used=_array(_INTEGER), z_hat=_array(_NUMBER))))
"""The predictions published at one model step (logged at the frame the robots stepped from):
dispersion of Z_hat(t+4) across the active robots, each robot's deviation (mean squared distance of
its Z_hat(t+4) to their centroid), the neighbours the server reported and those whose memory it used;
``z_hat`` (row-major, ``z_shape``) only when the export asks for it."""

PLANS = _object("csjepa.Plans", timestamp=_TIME, episode=_INTEGER, step=_INTEGER, sim_time_s=_NUMBER,
                robots=_array(_object(robot=_INTEGER, horizon_s=_NUMBER,
                                      waypoints=_array(_object(t_s=_NUMBER, x_m=_NUMBER, y_m=_NUMBER)))))
"""Each robot's planned path at one model step (waypoints at times after the step). The run record
holds no plans yet: a record that does gets a message source for this channel in mcap_export.py."""


@dataclass(frozen=True)
class Channel:
    """One MCAP channel: its topic and the JSON Schema of its messages (named by the schema's title)."""

    topic: str
    schema: dict

    @property
    def schema_name(self) -> str:
        return self.schema["title"]

    def schema_bytes(self) -> bytes:
        return json.dumps(self.schema, sort_keys=True).encode()


CHANNELS = {channel.topic: channel for channel in (
    Channel("/robots/positions", POSES_IN_FRAME),
    Channel("/robots/velocities", ROBOT_VELOCITIES),
    Channel("/links", COMMUNICATION_LINKS),
    Channel("/swarm", SWARM_METRICS),
    Channel("/scene", SCENE_UPDATE),
    Channel("/predictions", PREDICTIONS),
    Channel("/plans", PLANS),
)}
"""topic -> Channel. A channel is written only when the record has messages for it."""
