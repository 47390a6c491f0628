"""``Agent.load`` rejects hostile deployment checkpoints in one ``CheckpointError`` line, before it
builds anything: an agent_config beyond sane widths, a state_dict whose shapes describe another
model, and weights that are not dense float32 (sparse, complex, integer, half precision)."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from agents import Agent, AgentConfig, CheckpointError

REPO = Path(__file__).resolve().parents[1]
COMMITTED = REPO / "results" / "replication" / "runs" / "cs-jepa-seed0" / "deploy.pt"
FIRST = "encoder.net.0.weight"


@pytest.fixture(scope="module")
def payload(tmp_path_factory):
    """The raw payload of a freshly exported agent."""
    path = tmp_path_factory.mktemp("deploy") / "deploy.pt"
    Agent(seed=3).export(path, {"method": "cs-jepa", "seed": 3})
    return torch.load(path, weights_only=True)


def _doctored(payload, tmp_path, *, config=None, tensor=None) -> Path:
    """``payload`` with agent_config fields replaced and/or the first weight replaced, written out."""
    agent_config = {**payload["agent_config"], **(config or {})}
    state = dict(payload["state_dict"])
    if tensor is not None:
        state[FIRST] = tensor(state[FIRST])
    path = tmp_path / "doctored.pt"
    torch.save({**payload, "agent_config": agent_config, "state_dict": state}, path)
    return path


def _refused(path: Path, monkeypatch) -> str:
    """Load ``path``, expecting a one-line CheckpointError raised before any Agent is built."""
    def no_build(self, *args, **kwargs):
        pytest.fail("Agent.load built the model before rejecting the checkpoint")

    monkeypatch.setattr(Agent, "__init__", no_build)
    with pytest.raises(CheckpointError) as info:
        Agent.load(path)
    message = str(info.value)
    assert message and len(message.splitlines()) == 1, message
    return message


@pytest.mark.parametrize("config", [
    {"hidden": 10**12},
    {"latent": 4097},
    {"memory": 10**9},
    {"n_tokens": 10**7},
    {"token_dim": 5000},
    {"obs_dim": 10**6},
    {"horizons": list(range(1, 200))},
    {"horizons": [2, 10**9]},
], ids=lambda c: next(iter(c)) + "=" + str(next(iter(c.values())))[:12])
def test_an_agent_config_out_of_bounds_is_refused_before_building(payload, tmp_path, monkeypatch, config):
    message = _refused(_doctored(payload, tmp_path, config=config), monkeypatch)
    assert "agent_config" in message


def test_a_config_within_bounds_but_not_matching_the_weights_is_refused_before_building(payload, tmp_path,
                                                                                         monkeypatch):
    # Within every bound, but a model of ~2e8 weights that the file does not hold.
    path = _doctored(payload, tmp_path, config={"hidden": 4096, "n_tokens": 4096, "token_dim": 4096})
    assert "shape mismatch" in _refused(path, monkeypatch)


@pytest.mark.parametrize("make", [
    lambda t: t.to_sparse(),
    lambda t: t.to(torch.complex64) * (1 + 1j),
    lambda t: t.to(torch.int64),
    lambda t: t.to(torch.float16),
    lambda t: t.to(torch.bfloat16),
    lambda t: t.to(torch.float64),
], ids=["sparse", "complex64", "int64", "float16", "bfloat16", "float64"])
def test_weights_that_are_not_dense_float32_are_refused(payload, tmp_path, monkeypatch, make):
    message = _refused(_doctored(payload, tmp_path, tensor=make), monkeypatch)
    assert FIRST in message and ("float32" in message or "dense" in message), message


def test_meta_of_a_checkpoint_with_sparse_weights_is_refused_in_one_line(payload, tmp_path):
    # load_meta (what swarm-eval reads first) validates like load.
    path = _doctored(payload, tmp_path, tensor=lambda t: t.to_sparse())
    with pytest.raises(CheckpointError, match="dense"):
        Agent.load_meta(path)


def test_state_shapes_match_a_built_agent():
    from agents.agent import state_shapes

    for cfg in (AgentConfig(), AgentConfig(hidden=7, latent=5, memory=3, n_tokens=2, token_dim=4, horizons=(1, 3, 9))):
        built = Agent(cfg).state_dict()
        assert state_shapes(cfg) == {name: tuple(t.shape) for name, t in built.items()}
        assert list(state_shapes(cfg)) == list(built)


@pytest.mark.skipif(not COMMITTED.is_file(), reason="committed replication runs are not in this checkout")
def test_a_committed_deploy_checkpoint_still_loads_bitwise():
    # A guard that the new checks accept real checkpoints unchanged (it passes on the old code too).
    raw = torch.load(COMMITTED, map_location="cpu", weights_only=True)["state_dict"]
    loaded = Agent.load(COMMITTED).state_dict()
    assert list(loaded) == list(raw)
    for name, tensor in raw.items():
        assert loaded[name].dtype == tensor.dtype and torch.equal(loaded[name], tensor), name
