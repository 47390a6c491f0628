"""Unrolling the agent step over time: reference loops and the fused training unroll."""
from __future__ import annotations

import torch
from torch.nn import functional as F

from agents.agent import Agent
from agents.config import ACTIVE_CHANNEL
from agents.memory import gated_update, neighbor_mean, normalized_adjacency
from agents.window_unroll import window_unroll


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

    Same semantics as T calls of ``Agent.step_embedded`` with the masked neighbour mean (and as
    ``unroll_window_embedded_reference``), computed as ONE autograd node over the whole window
    (``agents.window_unroll``) with a hand-written backward, the neighbour mean taken of h (64
    columns) and no per-frame autograd graph. Gradients reach e (if it requires grad)
    and the GRU parameters; norm_adj and active get none. Under torch.no_grad nothing is saved.
    """
    _check_shapes(e, norm_adj)
    if not norm_adj.is_floating_point():
        raise ValueError("norm_adj must be the row-normalised float adjacency (agents.memory.normalized_adjacency)")
    if tuple(active.shape) != tuple(e.shape[:3]):
        raise ValueError(f"active {tuple(active.shape)} does not match [B,T,N] = {tuple(e.shape[:3])}")
    return window_unroll(e, active, norm_adj, agent.memory.cell)  # [B, N, 64]


def unroll_window_embedded_reference(
    agent: Agent, e: torch.Tensor, active: torch.Tensor, norm_adj: torch.Tensor
) -> torch.Tensor:
    """Per-frame reference of ``unroll_window_embedded`` (kept for tests and benchmarks), same
    signature and semantics, built from autograd's generic graph:
    - the neighbour mean is applied to the projected messages (A (W h) == W (A h) by linearity)
      as one baddbmm that also adds the e-half of the input projection,
    - the GRU gates run as one autograd node per frame (``agents.memory.gated_update``),
    - frame 0 needs no hidden/message matmul at all (h = 0).
    """
    _check_shapes(e, norm_adj)
    if not norm_adj.is_floating_point():
        raise ValueError("norm_adj must be the row-normalised float adjacency (agents.memory.normalized_adjacency)")
    memory = agent.memory
    cell = memory.cell
    weight_e, weight_mean = cell.weight_ih[:, : memory.latent], cell.weight_ih[:, memory.latent :]  # [192, 64] each
    # Time-major so every per-frame slice is contiguous. The e-projection is done per frame (same
    # FLOPs as one [B*T*N] GEMM) so the backward needs no [T, B, N, 192] stack of frame gradients.
    e_frames = e.transpose(0, 1).contiguous().unbind(0)  # T x [B, N, 64]
    adj_frames = norm_adj.transpose(0, 1).unbind(0)  # T x [B, N, N]
    keep_frames = active.transpose(0, 1).unsqueeze(-1).to(e.dtype).unbind(0)  # T x [B, N, 1]
    h = e.new_zeros(e.shape[0], e.shape[2], cell.hidden_size)  # [B, N, 64]
    for t, (e_t, adj, keep) in enumerate(zip(e_frames, adj_frames, keep_frames)):
        gi_e = F.linear(e_t, weight_e, cell.bias_ih)  # [B, N, 192]
        if t == 0:
            gi, gh = gi_e, cell.bias_hh  # h = 0: the neighbour mean is 0 and W_hh h = 0
        else:
            # Messages are projected before averaging: A (W h) == W (A h) by linearity.
            gi = torch.baddbmm(gi_e, adj, F.linear(h, weight_mean))  # [B, N, 192]
            gh = F.linear(h, cell.weight_hh, cell.bias_hh)  # [B, N, 192], bias fused into the GEMM
        h = gated_update(gi, gh, h, keep)  # [B, N, 64]
    return h


def unroll_window(agent: Agent, obs: torch.Tensor, adjacency: torch.Tensor) -> torch.Tensor:
    """GRU from zero over a window: obs[B,T,N,10], adjacency[B,T,N,N] bool -> h_last[B,N,64]."""
    _check_shapes(obs, adjacency)
    e = agent.encode(obs)  # [B, T, N, 64]
    active = obs[..., ACTIVE_CHANNEL] > 0.5  # [B, T, N]
    return unroll_window_embedded(agent, e, active, normalized_adjacency(adjacency).to(e.dtype))
