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
    - the e-half of the GRU input projection is done for all T frames in one matmul (e is
      precomputed; in stage 1 it is frozen, in stage 0 gradients still flow into it),
    - per frame, ONE matmul projects h by [W_ih_mean; W_hh] ([64 -> 384]); the neighbour mean is
      then applied to the projected messages (A (W h) == W (A h) by linearity) as one bmm,
    - frame 0 needs no matmul at all (h = 0).
    """
    _check_shapes(e, norm_adj)
    if not norm_adj.is_floating_point():
        raise ValueError("norm_adj must be the row-normalised float adjacency (agents.memory.normalized_adjacency)")
    memory = agent.memory
    cell = memory.cell
    gates = 3 * cell.hidden_size
    # Time-major so every per-frame slice is contiguous; unbind() keeps the backward to one stack
    # (indexing gi_e[:, t] would zero-fill and copy a full [B,T,N,192] gradient on every frame).
    gi_e_frames = memory.input_projection_e(e.transpose(0, 1)).unbind(0)  # T x [B, N, 192]
    adj_frames = norm_adj.transpose(0, 1).unbind(0)  # T x [B, N, N]
    keep_frames = active.transpose(0, 1).unsqueeze(-1).to(e.dtype).unbind(0)  # T x [B, N, 1]
    fused_weight = torch.cat([cell.weight_ih[:, memory.latent :], cell.weight_hh], dim=0)  # [384, 64]
    h = e.new_zeros(e.shape[0], e.shape[2], cell.hidden_size)  # [B, N, 64]
    for t, (gi_e, adj, keep) in enumerate(zip(gi_e_frames, adj_frames, keep_frames)):
        if t == 0:
            gi, gh = gi_e, cell.bias_hh  # h = 0: the neighbour mean is 0 and W_hh h = 0
        else:
            projected_mean, projected_h = torch.matmul(h, fused_weight.t()).split(gates, dim=-1)  # 2 x [B, N, 192]
            gi = torch.baddbmm(gi_e, adj, projected_mean)  # [B, N, 192]
            gh = projected_h + cell.bias_hh  # [B, N, 192]
        h = gru_from_projections(gi, gh, h) * keep  # [B, N, 64]
    return h


def unroll_window(agent: Agent, obs: torch.Tensor, adjacency: torch.Tensor) -> torch.Tensor:
    """GRU from zero over a window: obs[B,T,N,10], adjacency[B,T,N,N] bool -> h_last[B,N,64]."""
    _check_shapes(obs, adjacency)
    e = agent.encode(obs)  # [B, T, N, 64]
    active = obs[..., ACTIVE_CHANNEL] > 0.5  # [B, T, N]
    return unroll_window_embedded(agent, e, active, normalized_adjacency(adjacency).to(e.dtype))
