"""msgpack wire codec of the runtime: one encoder and one validating decoder per message kind.

Every message is a msgpack array ``[SCHEMA_VERSION, kind, run_hash, sender, episode, step, ...]``.
Float vectors travel as raw little-endian float32 bytes (the memory message carries
``WireSpec.memory_width`` float32, 64 = 256 B, plus a ~25 B header). The widths of the memory,
observation and prediction vectors come from the run's ``WireSpec`` (``spec=``), never from here.
``decode_*`` never raises anything but ``MessageRejected`` whose ``reason`` names the failed check;
receivers count rejections by reason and carry on.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import msgpack
import numpy as np

from swarm_runtime.wire_spec import WireSpec

SCHEMA_VERSION = 2
"""2: state and command carry the model step (one round trip per 0.1 s step), not a control tick."""
PLANAR = 2
"""Floats of a planar vector: an acceleration command, a neighbour offset."""

# Largest accepted payload per kind, bytes (a 1 MB message is rejected before unpacking).
MAX_BYTES = {"mem": 400, "cmd": 200, "state": 8192, "pred": 16384}

REJECT_REASONS = ("oversized", "not_msgpack", "bad_schema", "wrong_kind", "other_run",
                  "unknown_sender", "sender_mismatch", "bad_length", "non_finite", "bad_field")


class MessageRejected(Exception):
    """A message failed validation; ``reason`` is one of ``REJECT_REASONS``."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def run_hash(run_id: str) -> int:
    """32-bit short hash of a run id, carried in every message header."""
    return zlib.crc32(run_id.encode("utf-8")) & 0xFFFFFFFF


def _f32(values: np.ndarray, size: int) -> bytes:
    arr = np.ascontiguousarray(values, dtype="<f4").reshape(-1)
    if arr.size != size:
        raise ValueError(f"expected {size} float32, got {arr.size}")
    return arr.tobytes()


def _check_float_field(raw, size: int | None, pairs: bool = False) -> None:
    """A raw float32 field's type and length: ``size`` floats exactly (None: any count), an even
    count if ``pairs`` (2-D offsets)."""
    if not isinstance(raw, (bytes, bytearray)):
        raise MessageRejected("bad_field")
    if (size is not None and len(raw) != 4 * size) or len(raw) % (8 if pairs else 4):
        raise MessageRejected("bad_length")


def _finite(arr: np.ndarray) -> np.ndarray:
    if not np.isfinite(arr).all():
        raise MessageRejected("non_finite")
    return arr


def _floats(raw, size: int | None, what: str) -> np.ndarray:
    """Raw float32 bytes -> finite float32 array; ``size`` None accepts any multiple of 4 bytes."""
    _check_float_field(raw, size)
    return _finite(np.frombuffer(raw, dtype="<f4"))


def _float_fields(fields: list, sizes: list[int | None], pairs: list[bool]) -> list[np.ndarray]:
    """Several raw float32 fields of one message -> finite arrays, with ONE finiteness pass over all
    of them (a state has four; each separate numpy call costs more than its few floats).
    ``sizes``: exact float count or None (any); ``pairs``: the count must be even (2-D offsets)."""
    for raw, size, pair in zip(fields, sizes, pairs):
        _check_float_field(raw, size, pair)
    arr = _finite(np.frombuffer(b"".join(fields), dtype="<f4"))
    out, start = [], 0
    for raw in fields:
        stop = start + len(raw) // 4
        out.append(arr[start:stop])
        start = stop
    return out


def _unpack(payload: bytes, kind: str, expect_hash: int, n_robots: int) -> list:
    """Common header checks; returns the unpacked array."""
    if len(payload) > MAX_BYTES[kind]:
        raise MessageRejected("oversized")
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception:  # any msgpack failure: garbage bytes
        raise MessageRejected("not_msgpack") from None
    if not isinstance(msg, list) or len(msg) < 6 or msg[0] != SCHEMA_VERSION:
        raise MessageRejected("bad_schema")
    if msg[1] != kind:
        raise MessageRejected("wrong_kind")
    if msg[2] != expect_hash:
        raise MessageRejected("other_run")
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in msg[3:6]):
        raise MessageRejected("bad_field")
    if not 0 <= msg[3] < n_robots:
        raise MessageRejected("unknown_sender")
    return msg


@dataclass(frozen=True)
class Memory:
    """Memory message: robot ``sender``'s h after its model step ``step`` (h: [memory_width] float32)."""

    sender: int
    episode: int
    step: int
    sent_ns: int
    h: np.ndarray


def encode_memory(rh: int, sender: int, episode: int, step: int, sent_ns: int, h: np.ndarray, *,
                  spec: WireSpec) -> bytes:
    """Encode a memory message (~285 bytes on the wire at memory width 64)."""
    return msgpack.packb([SCHEMA_VERSION, "mem", rh, sender, episode, step, sent_ns,
                          _f32(h, spec.memory_width)], use_bin_type=True)


def decode_memory(payload: bytes, rh: int, n_robots: int, *, spec: WireSpec) -> Memory:
    """Validate and decode a memory message; raises ``MessageRejected``."""
    msg = _unpack(payload, "mem", rh, n_robots)
    if len(msg) != 8 or not isinstance(msg[6], int):
        raise MessageRejected("bad_field")
    return Memory(msg[3], msg[4], msg[5], msg[6], _floats(msg[7], spec.memory_width, "h"))


@dataclass(frozen=True)
class Command:
    """Robot -> server: acceleration command (normalised units / s) for model step ``step``, held for
    the step's control ticks; ``model_step_fired``: the robot ran its agent step (not skipped)."""

    sender: int
    episode: int
    step: int
    acc: np.ndarray  # [2]
    model_step_fired: bool


def encode_command(rh: int, sender: int, episode: int, step: int, acc: np.ndarray,
                   model_step_fired: bool) -> bytes:
    """Encode a command message."""
    return msgpack.packb([SCHEMA_VERSION, "cmd", rh, sender, episode, step, _f32(acc, PLANAR),
                          bool(model_step_fired)], use_bin_type=True)


def decode_command(payload: bytes, rh: int, n_robots: int) -> Command:
    """Validate and decode a command message; raises ``MessageRejected``."""
    msg = _unpack(payload, "cmd", rh, n_robots)
    if len(msg) != 8 or not isinstance(msg[7], bool):
        raise MessageRejected("bad_field")
    return Command(msg[3], msg[4], msg[5], _floats(msg[6], PLANAR, "acc"), msg[7])


@dataclass(frozen=True)
class State:
    """Server -> robot ``sender`` (the addressee): what it senses at the boundary of model step ``step``
    (-1: the pre-episode subscription round).

    obs: [obs_width] own observation; neighbors: ids of current communication neighbours; rel_pos /
    rel_vel: [K, 2] their locally sensed offsets; avoid_rel_pos: [M, 2] physically sensed nearby
    robots (separation); listen: ids whose memories the robot should subscribe to (neighbours and
    likely future neighbours); final: the episode (or run) ends after this step.
    """

    sender: int
    episode: int
    step: int
    obs: np.ndarray
    neighbors: tuple[int, ...]
    rel_pos: np.ndarray
    rel_vel: np.ndarray
    avoid_rel_pos: np.ndarray
    listen: tuple[int, ...]
    final: bool


def encode_state(rh: int, robot: int, episode: int, step: int, obs: np.ndarray, neighbors,
                 rel_pos: np.ndarray, rel_vel: np.ndarray, avoid_rel_pos: np.ndarray, listen,
                 final: bool, *, spec: WireSpec) -> bytes:
    """Encode a state message."""
    k = len(neighbors)
    return msgpack.packb([SCHEMA_VERSION, "state", rh, robot, episode, step, _f32(obs, spec.obs_width),
                          [int(j) for j in neighbors], _f32(rel_pos, PLANAR * k), _f32(rel_vel, PLANAR * k),
                          _f32(avoid_rel_pos, np.size(avoid_rel_pos)), [int(j) for j in listen],
                          bool(final)], use_bin_type=True)


def _ids(value, n_robots: int) -> tuple[int, ...]:
    if not isinstance(value, list) or not all(isinstance(j, int) and 0 <= j < n_robots for j in value):
        raise MessageRejected("bad_field")
    return tuple(value)


def decode_state(payload: bytes, rh: int, n_robots: int, *, spec: WireSpec) -> State:
    """Validate and decode a state message; raises ``MessageRejected``."""
    msg = _unpack(payload, "state", rh, n_robots)
    if len(msg) != 13 or not isinstance(msg[12], bool):
        raise MessageRejected("bad_field")
    nbrs = _ids(msg[7], n_robots)
    k = len(nbrs)
    obs, rel_pos, rel_vel, avoid = _float_fields([msg[6], msg[8], msg[9], msg[10]],
                                                 [spec.obs_width, PLANAR * k, PLANAR * k, None],
                                                 [False, True, True, True])
    return State(msg[3], msg[4], msg[5], obs, nbrs, rel_pos.reshape(k, PLANAR), rel_vel.reshape(k, PLANAR),
                 avoid.reshape(-1, PLANAR), _ids(msg[11], n_robots), msg[12])


@dataclass(frozen=True)
class Prediction:
    """Robot -> recorder: Z_hat [horizons, tokens, token_width] after model step ``step``, with the
    inputs it used.

    obs: [obs_width] the observation stepped; used: ids whose memories entered the neighbour mean;
    adjacency: ids of the neighbours the server reported at this step; h: [memory_width] new memory.
    """

    sender: int
    episode: int
    step: int
    z_hat: np.ndarray
    obs: np.ndarray
    neighbors: tuple[int, ...]
    used: tuple[int, ...]
    h: np.ndarray


def encode_prediction(rh: int, sender: int, episode: int, step: int, z_hat: np.ndarray,
                      obs: np.ndarray, neighbors, used, h: np.ndarray, *, spec: WireSpec) -> bytes:
    """Encode a prediction message (~9 kB at the default widths)."""
    return msgpack.packb([SCHEMA_VERSION, "pred", rh, sender, episode, step, _f32(z_hat, spec.z_size),
                          _f32(obs, spec.obs_width), [int(j) for j in neighbors], [int(j) for j in used],
                          _f32(h, spec.memory_width)], use_bin_type=True)


def decode_prediction(payload: bytes, rh: int, n_robots: int, *, spec: WireSpec) -> Prediction:
    """Validate and decode a prediction message; raises ``MessageRejected``."""
    msg = _unpack(payload, "pred", rh, n_robots)
    if len(msg) != 11:
        raise MessageRejected("bad_field")
    return Prediction(msg[3], msg[4], msg[5], _floats(msg[6], spec.z_size, "z").reshape(spec.z_shape),
                      _floats(msg[7], spec.obs_width, "obs"), _ids(msg[8], n_robots), _ids(msg[9], n_robots),
                      _floats(msg[10], spec.memory_width, "h"))
