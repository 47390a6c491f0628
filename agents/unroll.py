"""Unrolling the agent step over time: reference loop and the fused training unroll."""
from __future__ import annotations

import torch

from agents.agent import Agent
from agents.config import ACTIVE_CHANNEL
from agents.memory import gru_from_projections, neighbor_mean, normalized_adjacency


def _check_shapes(obs_or_e: torch.Tensor, adjacency: torch.Tensor) -> None:
    if obs_or_e.dim() != 4 or adjacency.dim() != 4:
        raise ValueError(f"expected [B,T,N,D] and [B,T,N,N], got {tuple(obs_or_e.shape)} and {tuple(adjacency.shape)}")
    b, t, n, _ = obs_or_e.shape
    if tuple(adjacency.shape) != (b, t, n, n):
        raise ValueError(f"adjacency {tuple(adjacency.shape)} does not match [B,T,N,N] = {(b, t, n, n)}")


def unroll_sequence(agent: Agent, obs: torch.Tensor, adjacency: torch.Tensor) -> torch.Tensor:
    """Continuous unroll from h = 0 at frame 0 with the plain step: obs[B,T,N,10], adj[B,T,N,N] bool
    -> h[B,T,N,64] (the memory after each frame). This is what robot processes compute together.
    """
    _check_shapes(obs, adjacency)
    b, steps, n, _ = obs.shape
    h = obs.new_zeros(b, n, agent.cfg.memory)  # [B, N, 64]
    history = []
    for t in range(steps):
        nbar = neighbor_mean(h, adjacency[:, t])  # [B, N, 64]: neighbours' h of t-1, adjacency of t
        h = agent.step(obs[:, t], nbar, h)  # [B, N, 64]
        history.append(h)
    return torch.stack(history, dim=1)  # [B, T, N, 64]


def unroll_window_embedded(
    agent: Agent, e: torch.Tensor, active: torch.Tensor, norm_adj: torch.Tensor
) -> torch.Tensor:
    """Fused training unroll from h = 0 over a window: e[B,T,N,64], active[B,T,N] bool,
    norm_adj[B,T,N,N] (row-normalised, see agents.memory.normalized_adjacency) -> h_last[B,N,64].

    Same semantics as T calls of ``Agent.step_embedded`` with the masked neighbour mean, but
    - the e-half of the GRU input projection is done for all T frames in one matmul (e is frozen),
    - per frame, ONE matmul projects h by [W_ih_mean; W_hh] ([64 -> 384]); the neighbour mean is
      then applied to the projected messages (A (W h) == W (A h) by linearity) as one bmm,
    - frame 0 needs no matmul at all (h = 0).
    """
    _check_shapes(e, norm_adj)
    memory = agent.memory
    cell = memory.cell
    width = cell.hidden_size
    gates = 3 * width
    gi_e = memory.input_projection_e(e)  # [B, T, N, 192]
    fused_weight = torch.cat([cell.weight_ih[:, memory.latent :], cell.weight_hh], dim=0)  # [384, 64]
    keep = active.unsqueeze(-1).to(e.dtype)  # [B, T, N, 1]
    steps = e.shape[1]
    h = e.new_zeros(e.shape[0], e.shape[2], width)  # [B, N, 64]
    gh_zero = cell.bias_hh.expand(e.shape[0], e.shape[2], gates)  # [B, N, 192]: W_hh 0 + b_hh
    for t in range(steps):
        if t == 0:
            gi, gh = gi_e[:, 0], gh_zero  # neighbour mean of zero memories is zero
        else:
            projected = torch.matmul(h, fused_weight.t())  # [B, N, 384]
            gi = torch.baddbmm(gi_e[:, t], norm_adj[:, t], projected[..., :gates])  # [B, N, 192]
            gh = projected[..., gates:] + cell.bias_hh  # [B, N, 192]
        h = gru_from_projections(gi, gh, h) * keep[:, t]  # [B, N, 64]
    return h


def unroll_window(agent: Agent, obs: torch.Tensor, adjacency: torch.Tensor) -> torch.Tensor:
    """GRU from zero over a window: obs[B,T,N,10], adjacency[B,T,N,N] bool -> h_last[B,N,64]."""
    _check_shapes(obs, adjacency)
    e = agent.encode(obs)  # [B, T, N, 64]
    active = obs[..., ACTIVE_CHANNEL] > 0.5  # [B, T, N]
    return unroll_window_embedded(agent, e, active, normalized_adjacency(adjacency).to(e.dtype))
