"""Run-record reading: a torn append-only stream keeps its complete frames; dispersion metric."""

import msgpack
import numpy as np

from swarm_common.atomic import atomic_write_json
from swarm_runtime.record import iter_stream, read_json
from swarm_runtime.stats import memory_wire_bytes, prediction_dispersion
from swarm_runtime.wire_spec import WireSpec


def test_torn_stream_keeps_complete_frames(tmp_path):
    path = tmp_path / "predictions.msgpack"
    frames = [bytes([i]) * (100 + i) for i in range(3)]
    blob = b"".join(msgpack.packb(f, use_bin_type=True) for f in frames)
    path.write_bytes(blob + msgpack.packb(b"x" * 500, use_bin_type=True)[:200])  # cut mid-frame
    assert list(iter_stream(path)) == frames
    assert list(iter_stream(tmp_path / "missing.msgpack")) == []


def test_prediction_dispersion_and_wire_size():
    z = np.zeros((2, 3, 2, 17, 65), dtype=np.float32)  # [T, N, 2, 17, 65]
    z[0, 1, 1] = 3.0  # robot 1 disagrees at t = 0 on the t+4 horizon
    mask = np.ones((2, 3), dtype=bool)
    assert prediction_dispersion(z, mask) == np.float32(0.5 * (9 * 2 / 9 + 0))  # mean of [2, 0]
    mask[0, 1] = False  # without robot 1 everyone agrees
    assert prediction_dispersion(z, mask) == 0.0
    assert np.isnan(prediction_dispersion(z, np.eye(2, 3, dtype=bool)))  # never two robots at once
    assert memory_wire_bytes(WireSpec.default()) <= 300


def test_json_is_written_atomically_and_read_back(tmp_path):
    path = tmp_path / "robots" / "3.json"  # the folder does not exist yet
    atomic_write_json(path, {"robot": 3, "sent": 1})
    atomic_write_json(path, {"robot": 3, "sent": 2}, indent=1)
    assert read_json(path) == {"robot": 3, "sent": 2}
    assert sorted(p.name for p in path.parent.iterdir()) == ["3.json"]  # no temporary left behind
    path.with_suffix(".tmp").write_text('{"robot": 3, "se')  # a writer killed mid-write...
    assert read_json(path) == {"robot": 3, "sent": 2}  # ...leaves the last complete file
    assert read_json(tmp_path / "missing.json") == {}
