"""Hand-fused whole-window GRU unroll: one autograd node for all T frames of a training window.

Semantics are exactly those of T calls of ``Agent.step_embedded`` with the masked neighbour mean
(``agents.unroll.unroll_window_embedded_reference``), gate order r, z, n as torch.nn.GRUCell; what
changes is the work layout (every choice below was measured on one CPU thread, B*N = 4608 rows):

- the neighbour mean is taken of h (64 columns, one small bmm) rather than of W_mean h (192
  columns): the batched 18 x 18 products cost ~5x less, the GEMM FLOPs are the same;
- the recurrent half of the reset/update pre-activations is accumulated by the GEMM itself into the
  input half (beta = 1), and b_hh[r, z] is folded into b_ih, so no elementwise add is needed;
- tanh is evaluated as 2 sigmoid(2x) - 1 (exact identity; ~3x cheaper than torch's CPU tanh here,
  float32 difference <= 2e-7);
- the backward writes d[n_h | r | z | n_i] into ONE [M, 256] buffer, so the hidden gradient (in
  n, r, z row order, against row-permuted W_hh) and the input gradient (r, z, n) are both
  contiguous-row views of it (no copies), and both bias gradients are one column sum;
- the e-projection and the weight gradients are per-frame GEMMs (the weight gradients accumulated
  in place, K = M = B*N), not one [T*M]-row GEMM each: on CPU they run at the same FLOP rate, and
  every buffer stays per frame (< glibc's 32 MiB mmap threshold), so buffers are recycled from the
  heap between training steps instead of being page-faulted in afresh on every call (a [T, B*N,
  192] block is ~57 MB at B = 256, N = 18 and made the first version slower than the reference).

Net effect: the same GEMM FLOPs and about as many GEMM calls as the reference (GEMMs are now
~70 % of the time), but no per-frame autograd graph (W_ih slice / gradient-accumulation nodes,
three-way dh sums), fewer elementwise passes, 3x narrower neighbour products and no CPU tanh.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch


@dataclass(frozen=True)
class _Weights:
    """The GRUCell parameters rearranged once per call for the per-frame GEMMs."""

    weight_e: torch.Tensor  # [3H, 64] columns of W_ih that multiply e (n rows doubled)
    weight_mean: torch.Tensor  # [3H, H] columns of W_ih that multiply the neighbour mean (n rows doubled)
    weight_hh_rz: torch.Tensor  # [2H, H]
    weight_hh_n: torch.Tensor  # [H, H]
    bias_fused: torch.Tensor  # [3H]: b_ih + (b_hh[r, z], 0), n part doubled like weight_e / weight_mean
    bias_hh_n: torch.Tensor  # [H]
    minus_one: torch.Tensor  # 0-dim -1 for the one-pass 2 s - 1


def _rearrange(weight_ih: torch.Tensor, bias_ih: torch.Tensor, weight_hh: torch.Tensor, bias_hh: torch.Tensor,
               latent: int) -> _Weights:
    width = weight_hh.shape[1]
    # The n rows of the input projection are doubled (exact in floating point): the GEMM then yields
    # 2 i_n directly for tanh(x) = 2 sigmoid(2x) - 1.
    row_scale = torch.ones(3 * width, 1, dtype=weight_ih.dtype, device=weight_ih.device)  # [3H, 1]
    row_scale[2 * width :] = 2.0
    bias_fused = bias_ih * row_scale[:, 0]
    bias_fused[: 2 * width] += bias_hh[: 2 * width]
    return _Weights(
        weight_e=weight_ih[:, :latent] * row_scale, weight_mean=weight_ih[:, latent:] * row_scale,
        weight_hh_rz=weight_hh[: 2 * width], weight_hh_n=weight_hh[2 * width :],
        bias_fused=bias_fused, bias_hh_n=bias_hh[2 * width :], minus_one=bias_hh.new_full((), -1.0),
    )


def _forward_frame(first: bool, e_t: torch.Tensor, h: torch.Tensor, adj_t: torch.Tensor, keep_t: torch.Tensor,
                   w: _Weights, out: tuple[torch.Tensor, ...] | None = None) -> tuple[torch.Tensor, ...]:
    """One GRU frame. e_t [M, 64], h [M, H] (h_{t-1}), adj_t [B, N, N], keep_t [M, 1] ->
    (h_next [M, H], pre [M, 3H] = reset | update | candidate, h_n [M, H], h - candidate [M, H],
    neighbour mean [M, H] or None at the first frame, where h = 0).

    ``out`` optionally gives the five (contiguous) buffers to write into (inference reuses them);
    without it every buffer is fresh (the training forward keeps them for the backward). GEMM
    outputs are always whole contiguous tensors: addmm into a strided slice goes through a copy.
    """
    rows, width = h.shape
    batch, n = adj_t.shape[0], adj_t.shape[1]
    h_next, pre, h_n, memory_minus_candidate, mean = out if out is not None else (None,) * 5
    pre = torch.addmm(w.bias_fused, e_t, w.weight_e.t(), out=pre)  # [M, 3H]: r, z, n pre-activations
    if first:
        mean = None
        h_n = w.bias_hh_n.expand(rows, width) if h_n is None else h_n.copy_(w.bias_hh_n)  # h = 0: biases only
    else:
        mean = torch.bmm(adj_t, h.view(batch, n, width), out=None if mean is None else mean.view(batch, n, width))
        mean = mean.view(rows, width)  # [M, H] masked mean of h_{t-1}
        pre.addmm_(mean, w.weight_mean.t())
        pre[:, : 2 * width].addmm_(h, w.weight_hh_rz.t())  # recurrent half of r, z, accumulated in place
        h_n = torch.addmm(w.bias_hh_n, h, w.weight_hh_n.t(), out=h_n)  # [M, H]
    gates = pre[:, : 2 * width].sigmoid_()  # [M, 2H]
    reset, update = gates[:, :width], gates[:, width:]
    candidate = pre[:, 2 * width :].addcmul_(reset, h_n, value=2.0)  # [M, H] 2x = 2 (i_n + r h_n) ...
    torch.add(w.minus_one, candidate.sigmoid_(), alpha=2.0, out=candidate)  # ... tanh(x) = 2 sigmoid(2x) - 1
    memory_minus_candidate = torch.sub(h, candidate, out=memory_minus_candidate)  # [M, H]
    h_next = torch.addcmul(candidate, update, memory_minus_candidate, out=h_next)  # (1 - z) n + z h
    h_next.mul_(keep_t)  # inactive robots hold 0
    return h_next, pre, h_n, memory_minus_candidate, mean


class _WindowUnroll(torch.autograd.Function):
    """h_last [M, H] of a GRU unrolled from 0 over a window. Inputs: e [T, M, 64] time-major
    (M = B*N), keep [T, M, 1] float, adj [T, B, N, N] row-normalised, then the four GRUCell
    parameters. ``adj`` and ``keep`` get no gradient."""

    @staticmethod
    def forward(ctx: Any, e: torch.Tensor, keep: torch.Tensor, adj: torch.Tensor, weight_ih: torch.Tensor,
                bias_ih: torch.Tensor, weight_hh: torch.Tensor, bias_hh: torch.Tensor) -> torch.Tensor:
        steps, rows, latent = e.shape
        width = weight_hh.shape[1]
        w = _rearrange(weight_ih, bias_ih, weight_hh, bias_hh, latent)
        memories = [e.new_zeros(rows, width)]  # memories[t] = h entering frame t
        states, means = [], []  # per frame (pre, h_n, h - candidate) and the mean (None at frame 0)
        for t in range(steps):
            h_next, *state, mean = _forward_frame(t == 0, e[t], memories[-1], adj[t], keep[t], w)
            states.append(state)
            means.append(mean)
            memories.append(h_next)
        h_last = memories.pop()  # not needed by the backward, so callers may modify it in place
        ctx.save_for_backward(e, keep, adj, weight_ih, weight_hh)
        # Internal per-frame buffers nobody else can reach: kept on ctx (no version counter needed).
        ctx.states, ctx.means, ctx.memories = states, means, memories
        return h_last

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad_out: torch.Tensor):
        e, keep, adj, weight_ih, weight_hh = ctx.saved_tensors
        states, means, memories = ctx.states, ctx.means, ctx.memories
        steps, rows, latent = e.shape
        width = weight_hh.shape[1]
        batch, n = adj.shape[1], adj.shape[2]
        need_e, need_wih, need_whh = ctx.needs_input_grad[0], ctx.needs_input_grad[3], ctx.needs_input_grad[5]
        weight_e, weight_mean = weight_ih[:, :latent].contiguous(), weight_ih[:, latent:].contiguous()
        weight_hh_nrz = torch.cat((weight_hh[2 * width :], weight_hh[: 2 * width]))  # [3H, H] rows n, r, z
        adj_t = adj.transpose(-1, -2)  # [T, B, N, N]: messages flow back from receivers to senders
        zeros, new = grad_out.new_zeros, grad_out.new_empty
        grad_weight_e, grad_weight_mean = zeros(3 * width, latent), zeros(3 * width, width)
        grad_weight_hh_nrz, column_sums = zeros(3 * width, width), zeros(4 * width)
        grad_e = new(steps, rows, latent) if need_e else None
        # d[n_h | r | z | n_i]: the hidden-side gradient (n, r, z) is [:, :3H], the input-side (r, z, n) [:, H:].
        grad_pre = new(rows, 4 * width)
        grad_hidden, grad_input = grad_pre[:, : 3 * width], grad_pre[:, width:]
        g, grad_direct, scratch, slope = new(rows, width), new(rows, width), new(rows, width), new(rows, 2 * width)
        grad_h = grad_out.contiguous()  # [M, H]: dL/dh leaving the frame being processed
        for t in reversed(range(steps)):
            pre, h_n, memory_minus_candidate = states[t]
            gates, candidate = pre[:, : 2 * width], pre[:, 2 * width :]
            reset, update = gates[:, :width], gates[:, width:]
            grad_n = grad_pre[:, 3 * width :]  # [M, H] d n pre-activation
            torch.mul(grad_h, keep[t], out=g)
            torch.mul(g, update, out=grad_direct)  # the part of dh_{t-1} through z h
            torch.sub(g, grad_direct, out=grad_n)  # g (1 - z)
            torch.mul(grad_n, candidate, out=scratch)
            grad_n.addcmul_(scratch, candidate, value=-1.0)  # x (1 - n^2)
            torch.addcmul(gates, gates, gates, value=-1.0, out=slope)  # s (1 - s) [M, 2H]
            torch.mul(grad_n, h_n, out=grad_pre[:, width : 2 * width])
            torch.mul(g, memory_minus_candidate, out=grad_pre[:, 2 * width : 3 * width])
            grad_pre[:, width : 3 * width].mul_(slope)  # d r, d z pre-activations
            torch.mul(grad_n, reset, out=grad_pre[:, :width])  # d (W_hh[n] h + b_hh[n])
            column_sums.add_(grad_pre.sum(dim=0))  # both bias gradients at once
            if need_wih:
                grad_weight_e.addmm_(grad_input.t(), e[t])
            if need_e:
                torch.mm(grad_input, weight_e, out=grad_e[t])
            if t == 0:
                break  # h_0 = 0 is a constant: no mean / hidden weight gradient, no dh_{-1}
            if need_wih:
                grad_weight_mean.addmm_(grad_input.t(), means[t])
            if need_whh:
                grad_weight_hh_nrz.addmm_(grad_hidden.t(), memories[t])
            grad_mean = torch.mm(grad_input, weight_mean)  # [M, H]
            grad_h = torch.addmm(grad_direct, grad_hidden, weight_hh_nrz)  # [M, H] through z h and W_hh h
            grad_h.view(batch, n, width).baddbmm_(adj_t[t], grad_mean.view(batch, n, width))  # through the mean
        grad_weight_ih = torch.cat((grad_weight_e, grad_weight_mean), dim=1) if need_wih else None  # [3H, 64 + H]
        grad_weight_hh = (torch.cat((grad_weight_hh_nrz[width:], grad_weight_hh_nrz[:width]))  # back to r, z, n
                          if need_whh else None)
        grad_bias_ih = column_sums[width:] if ctx.needs_input_grad[4] else None
        grad_bias_hh = (torch.cat((column_sums[width : 3 * width], column_sums[:width]))
                        if ctx.needs_input_grad[6] else None)
        return grad_e, None, None, grad_weight_ih, grad_bias_ih, grad_weight_hh, grad_bias_hh


def _window_unroll_inference(e: torch.Tensor, keep: torch.Tensor, adj: torch.Tensor, weight_ih: torch.Tensor,
                             bias_ih: torch.Tensor, weight_hh: torch.Tensor, bias_hh: torch.Tensor) -> torch.Tensor:
    """The forward of ``_WindowUnroll`` with nothing saved: one set of per-frame buffers, reused."""
    steps, rows, latent = e.shape
    width = weight_hh.shape[1]
    w = _rearrange(weight_ih, bias_ih, weight_hh, bias_hh, latent)
    new = e.new_empty
    h = e.new_zeros(rows, width)  # [M, H]
    buffers = [new(rows, width), new(rows, 3 * width), new(rows, width), new(rows, width), new(rows, width)]
    for t in range(steps):
        h_next, *_ = _forward_frame(t == 0, e[t], h, adj[t], keep[t], w, out=tuple(buffers))
        buffers[0], h = h, h_next  # the old memory becomes the next frame's output buffer
    return h


def window_unroll(e: torch.Tensor, active: torch.Tensor, norm_adj: torch.Tensor, cell: torch.nn.GRUCell) -> torch.Tensor:
    """GRU (``cell``'s parameters, input [e, neighbour mean]) from h = 0 over a window.

    e[B,T,N,64], active[B,T,N] bool, norm_adj[B,T,N,N] row-normalised float -> h_last[B,N,64].
    Gradients flow to e (if it requires grad) and the parameters of ``cell``; none to active or
    norm_adj. Under torch.no_grad (or with nothing requiring grad) nothing is saved for a backward.
    """
    batch, steps, n, latent = e.shape
    e_tm = e.transpose(0, 1).reshape(steps, batch * n, latent).contiguous()  # [T, M, 64] time-major
    keep = active.transpose(0, 1).reshape(steps, batch * n, 1).to(e.dtype)  # [T, M, 1]
    adj = norm_adj.detach().transpose(0, 1).to(e.dtype).contiguous()  # [T, B, N, N]
    params = (cell.weight_ih, cell.bias_ih, cell.weight_hh, cell.bias_hh)
    if torch.is_grad_enabled() and (e.requires_grad or any(p.requires_grad for p in params)):
        h_last = _WindowUnroll.apply(e_tm, keep, adj, *params)  # [M, 64]
    else:
        with torch.no_grad():
            h_last = _window_unroll_inference(e_tm, keep, adj, *params)  # [M, 64]
    return h_last.view(batch, n, cell.hidden_size)
