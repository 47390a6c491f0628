"""Wire codec: round trips, the memory message size, and rejection of every kind of bad message."""

import msgpack
import numpy as np
import pytest

from swarm_runtime import codec
from swarm_runtime.wire_spec import WireSpec

RH = codec.run_hash("run-a")
WIRE = WireSpec.default()


def test_memory_round_trip_and_size():
    h = np.random.default_rng(0).standard_normal(64).astype(np.float32)
    raw = codec.encode_memory(RH, 3, 1, 199, 1_700_000_000_000_000_000, h, spec=WIRE)
    assert len(raw) <= 300
    msg = codec.decode_memory(raw, RH, 16, spec=WIRE)
    assert (msg.sender, msg.episode, msg.step) == (3, 1, 199)
    np.testing.assert_array_equal(msg.h, h)


def test_state_command_prediction_round_trip():
    rel = np.arange(4, dtype=np.float32).reshape(2, 2)
    raw = codec.encode_state(RH, 2, 0, 7, np.ones(10), [1, 3], rel, -rel, np.zeros((1, 2)), [1, 3], False,
                             spec=WIRE)
    st = codec.decode_state(raw, RH, 4, spec=WIRE)
    assert st.neighbors == (1, 3) and st.step == 7 and st.rel_pos.shape == (2, 2)
    np.testing.assert_array_equal(st.rel_vel, -rel)
    cmd = codec.decode_command(codec.encode_command(RH, 1, 0, 7, np.array([0.5, -1.0]), True), RH, 4)
    assert cmd.model_step_fired and cmd.step == 7 and cmd.acc.tolist() == [0.5, -1.0]
    z = np.random.default_rng(1).standard_normal(WIRE.z_size).astype(np.float32)
    raw = codec.encode_prediction(RH, 0, 0, 5, z, np.zeros(10), [1], [], np.zeros(64), spec=WIRE)
    p = codec.decode_prediction(raw, RH, 4, spec=WIRE)
    assert p.z_hat.shape == WIRE.z_shape and p.used == () and p.neighbors == (1,)


def _mem(**over):
    fields = dict(ver=codec.SCHEMA_VERSION, kind="mem", rh=RH, sender=1, ep=0, step=3, ns=5,
                  h=np.zeros(64, dtype="<f4").tobytes())
    fields.update(over)
    return msgpack.packb(list(fields.values()), use_bin_type=True)


@pytest.mark.parametrize("payload, reason", [
    (b"\xc1\xff garbage", "not_msgpack"),
    (b"x" * (1 << 20), "oversized"),
    (_mem(ver=99), "bad_schema"),
    (_mem(kind="cmd"), "wrong_kind"),
    (_mem(rh=codec.run_hash("run-b")), "other_run"),
    (_mem(sender=40), "unknown_sender"),
    (_mem(h=b"\0" * 100), "bad_length"),
    (_mem(h=np.full(64, np.nan, dtype="<f4").tobytes()), "non_finite"),
    (_mem(h=np.full(64, np.inf, dtype="<f4").tobytes()), "non_finite"),
    (_mem(step="3"), "bad_field"),
    (msgpack.packb({"a": 1}), "bad_schema"),
])
def test_bad_memory_is_rejected_with_reason(payload, reason):
    with pytest.raises(codec.MessageRejected) as info:
        codec.decode_memory(payload, RH, 16, spec=WIRE)
    assert info.value.reason == reason
    assert reason in codec.REJECT_REASONS


def test_bad_state_neighbour_ids_rejected():
    raw = codec.encode_state(RH, 0, 0, 0, np.ones(10), [9], np.zeros((1, 2)), np.zeros((1, 2)),
                             np.zeros((0, 2)), [9], False, spec=WIRE)
    with pytest.raises(codec.MessageRejected):
        codec.decode_state(raw, RH, 4, spec=WIRE)


def _state(**over):
    fields = dict(ver=codec.SCHEMA_VERSION, kind="state", rh=RH, sender=0, ep=0, step=4,
                  obs=np.ones(10, dtype="<f4").tobytes(), nbrs=[1], rel_pos=np.zeros(2, dtype="<f4").tobytes(),
                  rel_vel=np.zeros(2, dtype="<f4").tobytes(), avoid=np.zeros(4, dtype="<f4").tobytes(),
                  listen=[1, 2], final=False)
    fields.update(over)
    return msgpack.packb(list(fields.values()), use_bin_type=True)


@pytest.mark.parametrize("payload, reason", [
    (_state(avoid=np.zeros(3, dtype="<f4").tobytes()), "bad_length"),  # offsets come in (x, y) pairs
    (_state(obs=np.ones(9, dtype="<f4").tobytes()), "bad_length"),
    (_state(rel_vel=np.zeros(4, dtype="<f4").tobytes()), "bad_length"),  # one neighbour: 2 floats
    (_state(avoid=np.array([0.0, np.nan], dtype="<f4").tobytes()), "non_finite"),  # the last field too
    (_state(rel_pos=np.array([np.inf, 0.0], dtype="<f4").tobytes()), "non_finite"),
    (_state(obs="ones"), "bad_field"),
])
def test_bad_state_is_rejected_with_reason(payload, reason):
    assert codec.decode_state(_state(), RH, 4, spec=WIRE).avoid_rel_pos.shape == (2, 2)  # the template is valid
    with pytest.raises(codec.MessageRejected) as info:
        codec.decode_state(payload, RH, 4, spec=WIRE)
    assert info.value.reason == reason
