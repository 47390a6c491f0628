"""Agent: config, encoder, neighbour mean, GRU semantics, predictor, paired initialisation."""
from __future__ import annotations

import pytest
import torch

from agents import Agent, AgentConfig, init_shared_state, neighbor_mean
from agents.memory import normalized_adjacency
from training.heads import AnchorHead, MeanTargetHead, RawDecoder


def _obs(b: int, n: int, seed: int, active_p: float = 0.8) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, n, 10, generator=g)  # [B, N, 10]
    active = torch.rand(b, n, generator=g) < active_p
    obs[..., 6] = 1.0
    obs[..., 7:] = 0.0
    return obs * active.unsqueeze(-1)


def test_config_defaults_and_strictness():
    from physics_server.observation import OBS_DIM

    cfg = AgentConfig()
    assert cfg.obs_dim == OBS_DIM == 10
    assert (cfg.hidden, cfg.latent, cfg.memory, cfg.n_tokens, cfg.token_dim, cfg.horizons) == (128, 64, 64, 17, 65, (2, 4))
    assert cfg.target_dim == 1105
    assert AgentConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match=r"unknown AgentConfig key\(s\): bogus "):
        AgentConfig.from_dict({"bogus": 1})
    with pytest.raises(ValueError):
        AgentConfig(horizons=(4, 2))
    with pytest.raises(ValueError):
        AgentConfig(hidden=0)


def test_shapes_and_inactive_memory_is_zero():
    agent = Agent(seed=3)
    obs = _obs(2, 5, seed=0)
    obs[0, 1] = 0.0  # inactive robot
    h = torch.randn(2, 5, 64)
    nbar = torch.randn(2, 5, 64)
    assert agent.encode(obs).shape == (2, 5, 64)
    h1 = agent.step(obs, nbar, h)
    assert h1.shape == (2, 5, 64)
    assert torch.equal(h1[0, 1], torch.zeros(64))
    active = obs[..., 6] > 0.5
    assert torch.equal(h1[~active], torch.zeros(int((~active).sum()), 64))
    assert (h1[active].abs().sum(-1) > 0).all()
    assert agent.predict_collective(h1).shape == (2, 5, 2, 17, 65)


def test_neighbor_mean_masked():
    h = torch.arange(3 * 4, dtype=torch.float32).reshape(1, 3, 4)
    adj = torch.tensor([[[False, True, True], [True, False, False], [False, False, False]]])
    out = neighbor_mean(h, adj)
    assert torch.allclose(out[0, 0], (h[0, 1] + h[0, 2]) / 2)
    assert torch.allclose(out[0, 1], h[0, 0])
    assert torch.equal(out[0, 2], torch.zeros(4))  # no neighbour -> zero
    rows = normalized_adjacency(adj).sum(-1)
    assert torch.allclose(rows, torch.tensor([[1.0, 1.0, 0.0]]))


def test_gru_matches_torch_grucell():
    agent = Agent(seed=1)
    e, nbar, h = torch.randn(7, 64), torch.randn(7, 64), torch.randn(7, 64)
    ours = agent.memory(e, nbar, h)
    reference = agent.memory.cell(torch.cat([e, nbar], dim=-1), h)
    assert torch.allclose(ours, reference, atol=1e-6)


def test_encoder_reads_only_first_seven_channels():
    agent = Agent(seed=0)
    assert agent.encoder.net[0].in_features == 7
    obs = _obs(1, 4, seed=1, active_p=1.0)
    poisoned = obs.clone()
    poisoned[..., 7:] = float("nan")
    assert torch.equal(agent.encode(obs), agent.encode(poisoned))
    with pytest.raises(ValueError, match="observation width"):
        agent.encode(obs[..., :9])


def test_predictor_stop_gradient_and_role_batching():
    agent = Agent(seed=2)
    h = torch.randn(3, 64, requires_grad=True)
    z = agent.predict_collective(h)  # [3, 2, 17, 65]
    # Gradient of the t+4 prediction w.r.t. the trunk flows only through the second pass:
    # the t+2 output enters the t+4 step detached, so d z4 / d(in_previous) exists but the
    # t+2 pass sees no gradient from z4 (checked via the horizon-0 embedding's gradient).
    z[:, 1].sum().backward()
    assert agent.predictor.horizon_embedding.grad[0].abs().sum() == 0
    assert agent.predictor.horizon_embedding.grad[1].abs().sum() > 0
    assert agent.predictor.in_previous.weight.grad.abs().sum() > 0
    # All roles batched == computing one role at a time by hand.
    with torch.no_grad():
        p = agent.predictor
        k = 5
        u = p.in_memory(h) + p.role_embedding[k] + p.horizon_embedding[0]
        z2_k = p.trunk(u)
        assert torch.allclose(z2_k, z[:, 0, k], atol=1e-6)
        u4 = p.in_memory(h) + p.role_embedding[k] + p.horizon_embedding[1] + p.in_previous(z2_k)
        assert torch.allclose(p.trunk(u4), z[:, 1, k], atol=1e-6)


def test_roles_distinguish_tokens():
    agent = Agent(seed=4)
    z = agent.predict_collective(torch.randn(2, 64))
    assert not torch.allclose(z[:, 0, 0], z[:, 0, 1])


def test_paired_initialisation_is_bitwise_identical():
    cfg = AgentConfig()
    torch.manual_seed(123)
    a = init_shared_state(cfg, seed=7)
    torch.manual_seed(999)  # the global RNG must not matter
    b = init_shared_state(cfg, seed=7)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    c = init_shared_state(cfg, seed=8)
    assert not all(torch.equal(a[k], c[k]) for k in a)
    # The anchor head (shared by both methods) depends only on the seed; the raw decoder is extra.
    anchor_cs, anchor_fr = AnchorHead(cfg, seed=7).state_dict(), AnchorHead(cfg, seed=7).state_dict()
    assert all(torch.equal(anchor_cs[k], anchor_fr[k]) for k in anchor_cs)
    decoder = RawDecoder(cfg, seed=7).state_dict()
    assert [v.shape for v in decoder.values()] != [v.shape for v in anchor_cs.values()]


def test_training_heads_shapes_and_sizes():
    cfg = AgentConfig()
    anchor, decoder, mean_head = AnchorHead(cfg), RawDecoder(cfg), MeanTargetHead(cfg)
    h = torch.randn(2, 3, 64)
    assert anchor(h).shape == (2, 3, 2, 64)
    assert mean_head(h).shape == (2, 3, 2, 64)
    assert decoder(torch.randn(2, 3, 2, 17, 65)).shape == (2, 3, 2, 17, 7)
    assert sum(p.numel() for p in decoder.parameters()) == 9_607  # the paper's raw decoder size
    assert sum(p.numel() for p in anchor.parameters()) == 16_832
