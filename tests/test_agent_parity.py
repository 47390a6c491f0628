"""Deployment parity: batched unrolls == per-robot B = N = 1 steps with explicit message passing."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from agents import Agent, unroll_sequence, unroll_window, unroll_window_embedded
from agents.memory import normalized_adjacency

TOL = 1e-5


pytestmark = pytest.mark.usefixtures("single_thread")


def _random_episode(steps: int, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """obs[T,N,10] with dropouts and a symmetric adjacency[T,N,N] between active robots only."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(steps, n, 2, generator=g)
    vel = torch.randn(steps, n, 2, generator=g) * 0.5
    task = torch.randn(steps, n, 2, generator=g) * 0.3
    active = torch.rand(steps, n, generator=g) > 0.15
    obs = torch.zeros(steps, n, 10)
    obs[..., 0:2], obs[..., 2:4], obs[..., 4:6], obs[..., 6] = pos, vel, task, 1.0
    obs = obs * active.unsqueeze(-1)
    upper = torch.triu(torch.rand(steps, n, n, generator=g) < 0.3, diagonal=1)
    adj = (upper | upper.transpose(-1, -2)) & active[:, :, None] & active[:, None, :]
    return obs, adj


def _pointmass_episode(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    pointmass = pytest.importorskip("physics_server.pointmass")
    cfg = pointmass.PointMassConfig(dropout_episode_prob=1.0)  # make sure robots drop out
    batch = pointmass.simulate(cfg, task="formation", n_robots=n, graph="small_world", n_episodes=1,
                               rng=np.random.default_rng(seed))
    obs = torch.from_numpy(batch.observations()[0])  # [T, N, 10]
    adj = torch.from_numpy(batch.adjacency[0])  # [T, N, N]
    assert not bool(batch.active.all()), "episode should contain inactive robots"
    return obs, adj


def _robot_processes(agent: Agent, obs: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
    """Each robot runs its own B = N = 1 step and only sees its neighbours' previous memories."""
    steps, n, _ = obs.shape
    memories = [torch.zeros(1, 1, 64) for _ in range(n)]  # what each robot keeps
    out = torch.zeros(steps, n, 64)
    with torch.no_grad():
        for t in range(steps):
            outbox = [m.clone() for m in memories]  # messages sent at t-1
            for i in range(n):
                received = [outbox[j] for j in range(n) if bool(adj[t, i, j])]
                nbar = torch.stack(received).mean(dim=0) if received else torch.zeros(1, 1, 64)
                memories[i] = agent.step(obs[t, i].reshape(1, 1, 10), nbar, memories[i])
                out[t, i] = memories[i][0, 0]
    return out  # [T, N, 64]


def _check_episode(agent: Agent, obs: torch.Tensor, adj: torch.Tensor, window_ends: list[int]) -> None:
    steps = obs.shape[0]
    with torch.no_grad():
        per_robot = _robot_processes(agent, obs, adj)  # [T, N, 64]
        batched = unroll_sequence(agent, obs[None], adj[None])[0]  # [T, N, 64]
        z_robot = agent.predict_collective(per_robot)
        z_batch = agent.predict_collective(batched)
    assert (per_robot - batched).abs().max() <= TOL
    assert (z_robot - z_batch).abs().max() <= TOL
    # Windows: GRU from zero at the window's first frame, fused training unroll vs robot processes.
    ends = torch.tensor(window_ends)
    frames = ends[:, None] + torch.arange(-15, 1)  # [W, 16]
    w_obs, w_adj = obs[frames], adj[frames]  # [W, 16, N, 10], [W, 16, N, N]
    with torch.no_grad():
        e = agent.encode(w_obs)
        h_fast = unroll_window_embedded(agent, e, w_obs[..., 6] > 0.5, normalized_adjacency(w_adj))
        h_window = unroll_window(agent, w_obs, w_adj)
        z_fast = agent.predict_collective(h_fast)  # [W, N, 2, 17, 65]
    for w, end in enumerate(window_ends):
        robots = _robot_processes(agent, obs[end - 15 : end + 1], adj[end - 15 : end + 1])[-1]  # [N, 64]
        with torch.no_grad():
            z_ref = agent.predict_collective(robots)
        assert (h_fast[w] - robots).abs().max() <= TOL
        assert (h_window[w] - robots).abs().max() <= TOL
        assert (z_fast[w] - z_ref).abs().max() <= TOL
    assert steps > max(window_ends)


def test_parity_random_episode():
    obs, adj = _random_episode(steps=40, n=6, seed=0)
    _check_episode(Agent(seed=11), obs, adj, window_ends=[15, 27, 39])


def test_parity_pointmass_episode():
    obs, adj = _pointmass_episode(n=10, seed=5)
    _check_episode(Agent(seed=12), obs, adj, window_ends=[15, 100, 195])


def test_fused_unroll_gradients_match_reference():
    agent = Agent(seed=13)
    obs, adj = _random_episode(steps=16, n=5, seed=1)
    obs, adj = obs[None].repeat(2, 1, 1, 1), adj[None].repeat(2, 1, 1, 1)
    e = agent.encode(obs).detach()
    active = obs[..., 6] > 0.5
    h_fast = unroll_window_embedded(agent, e, active, normalized_adjacency(adj))
    grads_fast = torch.autograd.grad(agent.predict_collective(h_fast).square().sum(), list(agent.memory.parameters()))
    h_ref = unroll_sequence(agent, obs, adj)[:, -1]
    grads_ref = torch.autograd.grad(agent.predict_collective(h_ref).square().sum(), list(agent.memory.parameters()))
    for g_fast, g_ref in zip(grads_fast, grads_ref):
        assert torch.allclose(g_fast, g_ref, rtol=1e-4, atol=1e-5)
