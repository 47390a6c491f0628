"""The codec refuses every malformed field a bus message can carry (schema version, sender id at
the swarm's edge, command and prediction fields, send time), with its reason."""

from __future__ import annotations


import msgpack
import numpy as np
import pytest


from swarm_runtime import codec
from swarm_runtime.wire_spec import WireSpec


RH = codec.run_hash("run-a")
WIRE = WireSpec.default()


def _pack(*fields) -> bytes:
    return msgpack.packb(list(fields), use_bin_type=True)


def _mem(ver=codec.SCHEMA_VERSION, sender=1, ns=5):
    return _pack(ver, "mem", RH, sender, 0, 3, ns, np.zeros(64, "<f4").tobytes())


def _cmd(acc=b"\0" * 8, fired=True, sender=1):
    return _pack(codec.SCHEMA_VERSION, "cmd", RH, sender, 0, 3, acc, fired)


def _pred(neighbors=(1,), used=(1,), sender=0):
    return _pack(codec.SCHEMA_VERSION, "pred", RH, sender, 0, 3, np.zeros(WIRE.z_size, "<f4").tobytes(),
                 np.zeros(10, "<f4").tobytes(), list(neighbors), list(used), np.zeros(64, "<f4").tobytes())


def _reason(decode, payload, n=4):
    sized = {} if decode is codec.decode_command else {"spec": WIRE}  # a command has no agent widths
    with pytest.raises(codec.MessageRejected) as info:
        decode(payload, RH, n, **sized)
    return info.value.reason


def test_templates_are_valid():
    codec.decode_memory(_mem(), RH, 4, spec=WIRE)
    codec.decode_command(_cmd(), RH, 4)
    codec.decode_prediction(_pred(), RH, 4, spec=WIRE)


@pytest.mark.parametrize("ver", [codec.SCHEMA_VERSION - 1, 0, codec.SCHEMA_VERSION + 1])
def test_any_other_schema_version_is_rejected(ver):
    # ``msg[0] > SCHEMA_VERSION`` let schema-1 (per-tick) messages through.
    assert _reason(codec.decode_memory, _mem(ver=ver)) == "bad_schema"


@pytest.mark.parametrize("sender", [4, -1])
def test_sender_id_just_outside_the_swarm_is_unknown(sender):
    # ``0 <= sender <= n_robots`` accepted id N.
    assert _reason(codec.decode_memory, _mem(sender=sender)) == "unknown_sender"
    assert _reason(codec.decode_command, _cmd(sender=sender)) == "unknown_sender"


def test_bad_command_fields_are_rejected():
    assert _reason(codec.decode_command, _cmd(fired=1)) == "bad_field"  # fired must be a bool
    for floats in (1, 3, 0):  # the acceleration is exactly 2 float32
        assert _reason(codec.decode_command, _cmd(acc=b"\0" * (4 * floats))) == "bad_length"


def test_bad_prediction_ids_are_rejected():
    assert _reason(codec.decode_prediction, _pred(used=(4,))) == "bad_field"  # used ids unchecked
    assert _reason(codec.decode_prediction, _pred(neighbors=(4,))) == "bad_field"


@pytest.mark.parametrize("ns", ["5", 1.5, None])
def test_memory_send_time_must_be_an_integer(ns):
    # the callback thread computes time_ns() - sent_ns; a str would raise inside it.
    assert _reason(codec.decode_memory, _mem(ns=ns)) == "bad_field"
