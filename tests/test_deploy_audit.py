"""Deployment audit and strict checkpoint loading."""
from __future__ import annotations

import inspect
import subprocess
import sys

import pytest
import torch

from agents import Agent, AgentConfig, CheckpointError, neighbor_mean
from agents.checkpoint import DEPLOY_FORMAT_VERSION
from training.describe import describe_text, parameter_counts

DEPLOYED_PREFIXES = ("encoder.", "memory.", "predictor.")
FORBIDDEN_WORDS = ("target", "token", "anchor", "decoder", "probe", "label", "clock")


def _obs(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    obs = torch.zeros(1, n, 10)
    obs[..., :6] = torch.rand(1, n, 6, generator=g)
    obs[..., 6] = 1.0
    return obs


def test_deployed_interfaces_take_no_privileged_input():
    assert list(inspect.signature(Agent.predict_collective).parameters) == ["self", "h"]
    assert list(inspect.signature(Agent.step).parameters) == ["self", "obs", "neighbor_mean", "h"]
    assert list(inspect.signature(Agent.export).parameters) == ["self", "path", "meta"]


def test_clock_and_action_channels_are_ignored_by_construction():
    agent = Agent(seed=5)
    obs = _obs(4, 0)
    poisoned = obs.clone()
    poisoned[..., 7:] = float("nan")  # clock + actions
    h = torch.zeros(1, 4, 64)
    adj = torch.tensor([[[0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 0]]], dtype=torch.bool)
    with torch.no_grad():
        for _ in range(3):
            nbar = neighbor_mean(h, adj)
            h_clean, h_poison = agent.step(obs, nbar, h), agent.step(poisoned, nbar, h)
            assert torch.equal(h_clean, h_poison)
            h = h_clean
        assert torch.equal(agent.predict_collective(h), agent.predict_collective(h_poison))
    # No parameter of the agent is wide enough to read channels 7..9.
    assert all(p.shape[-1] != 10 for p in agent.parameters())


def test_export_holds_only_deployed_parameters(tmp_path):
    agent = Agent(seed=6)
    path = tmp_path / "deploy.pt"
    agent.export(path, {"method": "cs-jepa", "seed": 6})
    payload = torch.load(path, weights_only=True)
    assert payload["kind"] == "deploy" and payload["format_version"] == DEPLOY_FORMAT_VERSION
    keys = list(payload["state_dict"])
    assert all(k.startswith(DEPLOYED_PREFIXES) for k in keys)
    assert not [k for k in keys if any(word in k.lower() for word in FORBIDDEN_WORDS)]
    count = sum(t.numel() for t in payload["state_dict"].values())
    for method in ("cs-jepa", "future-recon"):
        assert count == parameter_counts(method)["deployed"] == agent.deployed_parameter_count()
    assert list(tmp_path.iterdir()) == [path]  # atomic write left no temp file
    loaded = Agent.load(path)
    assert Agent.load_meta(path) == {"method": "cs-jepa", "seed": 6}
    h = torch.randn(2, 3, 64)
    with torch.no_grad():
        assert torch.equal(loaded.predict_collective(h), agent.predict_collective(h))


def test_parameter_counts_match_between_methods():
    cs, fr = parameter_counts("cs-jepa"), parameter_counts("future-recon")
    assert cs["deployed"] == fr["deployed"]
    assert fr["trainable_stage1"] - cs["trainable_stage1"] == fr["raw_decoder"] == 9_607
    assert cs["deployed_with_probe"] == cs["deployed"] + 1105 * 10 + 10
    text = describe_text()
    assert "123,713" in text and f"{cs['deployed']:,}" in text
    with pytest.raises(ValueError):
        parameter_counts("bogus")


def test_agents_package_imports_torch_only():
    code = (
        "import sys, agents, agents.unroll, agents.checkpoint;"
        "bad=[m for m in sys.modules if m.split('.')[0] in ('training','physics_server','swarm_runtime')];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr


def _assert_one_line_error(path, match: str) -> None:
    with pytest.raises(CheckpointError, match=match) as info:
        Agent.load(path)
    assert "\n" not in str(info.value)


@pytest.fixture()
def good_payload(tmp_path):
    path = tmp_path / "good.pt"
    Agent(seed=1).export(path, {"note": "x"})
    return torch.load(path, weights_only=True)


def test_strict_load_rejects_bad_files(tmp_path, good_payload):
    _assert_one_line_error(tmp_path / "missing.pt", "not found")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a checkpoint")
    _assert_one_line_error(garbage, "not a torch checkpoint")
    good = tmp_path / "full.pt"
    torch.save(good_payload, good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    _assert_one_line_error(truncated, "not a torch checkpoint")
    plain = tmp_path / "plain.pt"
    torch.save(Agent(seed=1).state_dict(), plain)  # a bare state dict, not a deployment export
    _assert_one_line_error(plain, "kind")


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda p: p.update(kind="stage1"), "kind"),
        (lambda p: p.update(format_version=2), "format_version"),
        (lambda p: p.update(extra=1), "top-level keys"),
        (lambda p: p["state_dict"].pop("memory.cell.weight_hh"), "missing keys"),
        (lambda p: p["state_dict"].update({"anchor.weight": torch.zeros(3)}), "unexpected keys"),
        (lambda p: p["state_dict"].update({"memory.cell.bias_hh": torch.zeros(5)}), "shape mismatch"),
        (lambda p: p["state_dict"]["predictor.role_embedding"].fill_(float("nan")), "non-finite"),
        (lambda p: p["agent_config"].update(bogus=1), "invalid agent_config"),
    ],
)
def test_strict_load_rejects_mismatched_content(tmp_path, good_payload, mutate, match):
    mutate(good_payload)
    path = tmp_path / "bad.pt"
    torch.save(good_payload, path)
    _assert_one_line_error(path, match)


def test_export_rejects_non_plain_meta(tmp_path):
    with pytest.raises(TypeError, match="plain JSON"):
        Agent(seed=0).export(tmp_path / "x.pt", {"path": tmp_path})
    assert not list(tmp_path.iterdir())


def test_load_accepts_non_default_config(tmp_path):
    agent = Agent(AgentConfig(hidden=32), seed=2)
    agent.export(tmp_path / "small.pt", {})
    assert Agent.load(tmp_path / "small.pt").cfg.hidden == 32
