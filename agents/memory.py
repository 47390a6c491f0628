"""Masked neighbour mean and the GRU memory update (GRUCell semantics)."""
from __future__ import annotations

import torch
from torch import nn

from agents.config import AgentConfig


def normalized_adjacency(adjacency: torch.Tensor) -> torch.Tensor:
    """Row-normalise a boolean adjacency: A[..., i, j] / deg(i); rows without neighbours stay 0.

    adjacency[..., N, N] (bool or 0/1) -> float32 [..., N, N]; row i averages the senders j of i.
    """
    adj = adjacency.to(torch.float32)  # [..., N, N]
    degree = adj.sum(dim=-1, keepdim=True)  # [..., N, 1]
    return adj / degree.clamp_min(1.0)  # [..., N, N]


def neighbor_mean(h: torch.Tensor, adjacency: torch.Tensor) -> torch.Tensor:
    """Mean of the neighbours' memories: h[B,N,64], adjacency[B,N,N] bool -> [B,N,64].

    Zero for a robot without neighbours (the paper's masked mean). Row i of ``adjacency`` marks the
    robots whose memory robot i receives.
    """
    if adjacency.shape[-1] != h.shape[-2] or adjacency.shape[-2] != h.shape[-2]:
        raise ValueError(f"adjacency {tuple(adjacency.shape)} does not match memories {tuple(h.shape)}")
    return torch.matmul(normalized_adjacency(adjacency).to(h.dtype), h)  # [B, N, 64]


class MemoryCell(nn.Module):
    """GRU over the input [e, neighbour mean] with memory h (parameters laid out as torch GRUCell).

    weight_ih is split by column: [:, :latent] multiplies e, [:, latent:] the neighbour mean, which
    lets training project the (frozen) embeddings of all frames in one matmul.
    """

    def __init__(self, cfg: AgentConfig) -> None:
        super().__init__()
        self.latent = cfg.latent
        self.cell = nn.GRUCell(cfg.latent + cfg.memory, cfg.memory)

    def forward(self, e: torch.Tensor, nbar: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """One GRU step: e[...,64], nbar[...,64], h[...,64] -> h'[...,64] (exactly torch.nn.GRUCell).

        The fused ``torch.gru_cell`` op rather than a dozen separate gate ops: a robot runs this
        once per model step at batch 1, where each separate op costs more than its arithmetic.
        (The training unroll, ``agents.window_unroll``, implements the same gates with its own
        backward; tests hold the two to float32 rounding.)
        """
        cell = self.cell
        x = torch.cat((e, nbar), dim=-1)  # [..., 128]
        h_next = torch.gru_cell(x.reshape(-1, x.shape[-1]), h.reshape(-1, h.shape[-1]),
                                cell.weight_ih, cell.weight_hh, cell.bias_ih, cell.bias_hh)  # [M, 64]
        return h_next.reshape(h.shape)  # [..., 64]


class _GatedUpdate(torch.autograd.Function):
    """GRUCell gates (torch.nn.GRUCell formulas, gate order r, z, n) times the active mask, with a
    hand-written backward: autograd's generic graph for the gates spends most of a training unroll
    in chunk/split backward concatenations and a dozen small elementwise passes per frame."""

    @staticmethod
    def forward(ctx, gi: torch.Tensor, gh: torch.Tensor, h: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        width = h.shape[-1]
        i_rz, i_n = gi.split((2 * width, width), dim=-1)  # [..., 2H], [..., H]
        h_rz, h_n = gh.split((2 * width, width), dim=-1)
        gates = torch.sigmoid(i_rz + h_rz)  # [..., 2H]: reset | update
        reset, update = gates.chunk(2, dim=-1)
        candidate = torch.tanh(torch.addcmul(i_n, reset, h_n))  # [..., H]
        memory_minus_candidate = h - candidate  # [..., H]
        h_next = torch.addcmul(candidate, update, memory_minus_candidate) * keep  # [..., H]
        ctx.save_for_backward(gates, candidate, h_n, memory_minus_candidate, keep)
        return h_next

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        gates, candidate, h_n, memory_minus_candidate, keep = ctx.saved_tensors
        width = candidate.shape[-1]
        reset, update = gates.chunk(2, dim=-1)
        g = grad_out * keep  # [..., H]
        grad_h = g * update  # [..., H]
        # Both gradients are written into preallocated [.., 3H] buffers (no concatenation).
        grad_gi = torch.empty(*g.shape[:-1], 3 * width, dtype=g.dtype, device=g.device)  # [..., 3H]
        grad_gh = torch.empty_like(grad_gi)
        grad_n_pre = grad_gi[..., 2 * width :]
        torch.mul(g - grad_h, 1.0 - candidate * candidate, out=grad_n_pre)  # d tanh pre-activation
        sigmoid_slope = gates * (1.0 - gates)  # [..., 2H]
        torch.mul(grad_n_pre * h_n, sigmoid_slope[..., :width], out=grad_gi[..., :width])  # d reset pre
        torch.mul(g * memory_minus_candidate, sigmoid_slope[..., width:], out=grad_gi[..., width : 2 * width])
        grad_gh[..., : 2 * width] = grad_gi[..., : 2 * width]
        torch.mul(grad_n_pre, reset, out=grad_gh[..., 2 * width :])
        grad_keep = None
        if ctx.needs_input_grad[3]:
            h_next = torch.addcmul(candidate, update, memory_minus_candidate)  # [..., H]
            grad_keep = (grad_out * h_next).sum_to_size(keep.shape)
        return grad_gi, grad_gh, grad_h, grad_keep


def gated_update(gi: torch.Tensor, gh: torch.Tensor, h: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """GRUCell update from the projections gi = W_ih x + b_ih and gh = W_hh h + b_hh, times ``keep``
    (a [..., 1] float mask), with a fused backward."""
    return _GatedUpdate.apply(gi, gh.expand_as(gi), h, keep)
