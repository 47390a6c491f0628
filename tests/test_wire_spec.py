"""The run's WireSpec: built from the agent's config, it sizes every message and record array, is
stored in the run record, and `swarm-run --agent` refuses an agent of other widths up front."""

from __future__ import annotations

import hashlib
import json

import msgpack
import numpy as np
import pytest

from agents.agent import Agent
from agents.config import AgentConfig
from physics_server.observation import ACTIVE_CHANNEL, OBS_CHANNELS, OBS_DIM
from swarm_runtime import codec
from swarm_runtime.config import RunConfig
from swarm_runtime.faults import FaultModel
from swarm_runtime.inbox import MemoryInbox
from swarm_runtime.record import load_record
from swarm_runtime.robot import RobotNode
from swarm_runtime.robot_events import RobotToken, ServerToken
from swarm_runtime.run_cli import main as swarm_run_main
from swarm_runtime.wire_spec import WireSpec
from test_record_robustness import EPISODES, ROBOTS, STEPS, _episode_arrays
from test_server_node_inprocess import _Sample

WIRE = WireSpec.default()
SMALL = WireSpec(memory_width=8, obs_width=OBS_DIM, horizons=1, tokens=3, token_width=5)


def test_the_default_spec_is_the_default_agents_and_the_worlds_observation():
    cfg = AgentConfig()
    assert WIRE == WireSpec.from_agent_config(cfg)
    assert (WIRE.memory_width, WIRE.obs_width) == (cfg.memory, cfg.obs_dim)
    assert WIRE.z_shape == (cfg.n_horizons, cfg.n_tokens, cfg.token_dim) and WIRE.z_size == cfg.n_horizons * cfg.target_dim
    assert WIRE.obs_width == OBS_DIM == len(OBS_CHANNELS) and OBS_CHANNELS[ACTIVE_CHANNEL] == "active"


def test_the_wire_bytes_are_those_of_schema_2():
    # sha256 of the same messages encoded by the codec of commit 6a15706 (module-constant widths).
    rng = np.random.default_rng(7)
    rh = codec.run_hash("wire-golden")
    h = rng.standard_normal(WIRE.memory_width).astype(np.float32)
    obs = rng.standard_normal(WIRE.obs_width).astype(np.float32)
    rel = rng.standard_normal((3, 2)).astype(np.float32)
    z = rng.standard_normal(WIRE.z_shape).astype(np.float32)
    messages = {
        "mem": codec.encode_memory(rh, 3, 1, 42, 1_700_000_000_123_456_789, h, spec=WIRE),
        "state": codec.encode_state(rh, 2, 1, 42, obs, [0, 3, 5], rel, -rel, rel[:1], [0, 3, 5, 7], True, spec=WIRE),
        "cmd": codec.encode_command(rh, 2, 1, 42, np.array([0.25, -0.5], np.float32), True),
        "pred": codec.encode_prediction(rh, 3, 1, 42, z, obs, [0, 5], [5], h, spec=WIRE),
    }
    assert {kind: (len(raw), hashlib.sha256(raw).hexdigest()) for kind, raw in messages.items()} == {
        "mem": (282, "c9f14bad8071e53697c860f91ba86bb38e9af020601eda6c71af05c9544c6876"),
        "state": (130, "debe71a8e4da5158ce920bc772f7878eaf5c45e0d61200c5487ade20fc74da42"),
        "cmd": (25, "c9560053765d96052c9e523723c4a72ecbb8f34ef2cfdea7db9454f91669a3b9"),
        "pred": (9164, "9f4b6db8436e243f1745da1c6b96442da0dad901e116a02ecbab333084e193bf"),
    }
    assert codec.SCHEMA_VERSION == 2


def test_the_codec_takes_its_widths_from_the_spec():
    rh = codec.run_hash("small")
    raw = codec.encode_memory(rh, 1, 0, 3, 5, np.arange(8, dtype=np.float32), spec=SMALL)
    assert codec.decode_memory(raw, rh, 4, spec=SMALL).h.tolist() == list(range(8))
    with pytest.raises(codec.MessageRejected, match="bad_length"):
        codec.decode_memory(raw, rh, 4, spec=WIRE)  # a memory of another width is refused
    with pytest.raises(ValueError, match="expected 64 float32, got 8"):
        codec.encode_memory(rh, 1, 0, 3, 5, np.zeros(8, np.float32), spec=WIRE)
    empty = np.zeros((0, 2), np.float32)
    state = codec.encode_state(rh, 0, 0, 0, np.ones(OBS_DIM), [], empty, empty, empty, [], False, spec=SMALL)
    with pytest.raises(codec.MessageRejected, match="bad_length"):
        codec.decode_state(state, rh, 4, spec=WireSpec(**{**SMALL.to_dict(), "obs_width": OBS_DIM - 1}))
    pred = codec.encode_prediction(rh, 0, 0, 0, np.ones(SMALL.z_shape), np.ones(OBS_DIM), [], [], np.ones(8),
                                   spec=SMALL)
    assert codec.decode_prediction(pred, rh, 4, spec=SMALL).z_hat.shape == SMALL.z_shape


def test_the_spec_round_trips_and_is_checked():
    assert WireSpec.from_dict(json.loads(json.dumps(SMALL.to_dict()))) == SMALL
    with pytest.raises(ValueError, match="unknown WireSpec key"):
        WireSpec.from_dict({**SMALL.to_dict(), "colour": 1})
    with pytest.raises(ValueError, match="memory_width must be a positive int"):
        WireSpec(**{**SMALL.to_dict(), "memory_width": 0})
    assert SMALL.mismatches(SMALL) == []
    assert WIRE.mismatches(SMALL) == ["memory width 8 != 64", "horizons 1 != 2", "tokens 3 != 17",
                                      "token width 5 != 65"]


def test_the_run_config_carries_the_spec_and_older_records_read_as_the_default():
    cfg = RunConfig(robots=4, wire=SMALL)
    assert RunConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    older = {k: v for k, v in RunConfig(robots=4).to_dict().items() if k != "wire"}  # written before the field
    assert RunConfig.from_dict(older).wire == WIRE
    with pytest.raises(ValueError, match="wire must be a wire-spec mapping"):
        RunConfig(robots=4, wire=[1, 2])
    # the record-size limit counts the spec's prediction floats
    RunConfig(robots=16, episodes=100, steps=1000, wire=SMALL)
    with pytest.raises(ValueError, match="GiB"):
        RunConfig(robots=16, episodes=100, steps=1000)


def test_a_record_is_read_with_the_widths_it_was_written_with(tmp_path):
    cfg = RunConfig(robots=ROBOTS, episodes=EPISODES, steps=STEPS, faults="clean", run_id="small-wire", wire=SMALL)
    (tmp_path / "config.json").write_text(json.dumps(cfg.to_dict()))
    (tmp_path / "episodes").mkdir()
    np.savez(tmp_path / "episodes" / "episode_000.npz", **_episode_arrays(0))
    rh = codec.run_hash(cfg.run_id)
    obs = np.zeros(OBS_DIM, np.float32)
    obs[ACTIVE_CHANNEL] = 1.0
    with open(tmp_path / "predictions.msgpack", "wb") as fh:
        raw = codec.encode_prediction(rh, 1, 0, 2, np.full(SMALL.z_shape, 3.0), obs, [0], [0], np.ones(8), spec=SMALL)
        fh.write(msgpack.packb([1, raw], use_bin_type=True))
    rec = load_record(tmp_path)
    assert rec.z_hat.shape == (EPISODES, STEPS, ROBOTS) + SMALL.z_shape and rec.pred_h.shape[-1] == 8
    assert rec.pred_rejected == 0 and rec.predicted_active.sum() == 1 and rec.z_hat[0, 2, 1].max() == 3.0


def test_the_inbox_mean_has_the_memory_width():
    box = MemoryInbox(0, FaultModel(RunConfig(robots=4, faults="clean").fault, 0, 0, 20, 4), 8)
    assert box.neighbor_mean([1], {1}, 3)[0].shape == (8,)


def test_a_robot_refuses_an_agent_of_other_widths(tmp_path):
    cfg = RunConfig(robots=2, faults="clean", steps=2, run_id="widths")
    with pytest.raises(ValueError, match="memory width 32 != 64"):
        RobotNode(0, cfg, port=0, agent=Agent(AgentConfig(memory=32), seed=0), out_dir=tmp_path)
    node = RobotNode(0, cfg.with_(wire=WireSpec.from_agent_config(AgentConfig(memory=32))), port=0,
                     agent=Agent(AgentConfig(memory=32), seed=0), out_dir=tmp_path)
    assert node.h.shape == (1, 1, 32) and node.nbar_np.shape == (32,)


def test_robot_callbacks_queue_typed_events(tmp_path):
    node = RobotNode(0, RunConfig(robots=3, faults="clean", steps=2, run_id="typed"), port=0, agent=Agent(seed=0),
                     out_dir=tmp_path)
    node._on_robot_alive(_Sample("csjepa/typed/alive/robot/2", kind="SampleKind.DELETE"))
    node._on_server_alive(_Sample("csjepa/typed/alive/server", kind="SampleKind.PUT"))
    assert node.events.get_nowait() == RobotToken(2, gone=True)
    assert node.events.get_nowait() == ServerToken(gone=False)


def test_swarm_run_refuses_an_agent_of_another_memory_width_before_starting(tmp_path, capsys):
    path = tmp_path / "narrow.pt"
    Agent(AgentConfig(memory=32), seed=1).export(path, {})
    out = tmp_path / "run"
    assert swarm_run_main(["--robots", "5", "--agent", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"swarm-run: error: --agent {path}:"), err
    assert "memory width 32 != 64" in err[0], err
    assert not out.exists()  # refused before any file or process


def test_swarm_run_accepts_an_agent_of_the_runs_widths_with_other_hidden_sizes(tmp_path):
    from swarm_runtime.run_cli import _check_agent

    path = tmp_path / "small.pt"
    Agent(AgentConfig(hidden=32), seed=2).export(path, {})
    _check_agent(path, WIRE)  # only the widths on the wire must match
