"""The stage-1 target term (L_CS or L_FR) fused with the predictor it trains, chunk by chunk.

Numerically this is ``stage1_loss``'s target term applied to ``agent.predict_collective(h)``
(and the raw decoder for Future-Recon); ``tests/test_fused_target_loss.py`` checks values and
gradients against that reference. Why fuse: the predictor expands every robot to 2 x 17 tokens of
width 128, so a paper batch (B = 256, N = 18) carries [78k, 128] activations per horizon. Built as
one autograd graph, each of ~15 elementwise passes (broadcast add, ReLU and its backward, stack,
loss, mask, ...) streams 40-80 MB through memory, which cost as much as the GEMMs. Here the work
is cut into chunks of whole windows small enough to stay in cache, and each chunk runs forward,
loss and backward at once (the gradient of a sum of per-row losses is known as soon as the rows
are: the pattern of fused linear + cross-entropy kernels). The forward returns the loss and keeps
the already computed gradients, which ``backward`` only scales by the incoming gradient.

Stop-gradient through the first prediction (paper): the t+4 step reads sg(Z_hat_{t+2}), so the
t+2 tokens receive gradient only from their own loss (and, for Future-Recon, through the decoder).
"""
from __future__ import annotations

import torch
from torch.nn import functional as F

from agents.predictor import CollectivePredictor
from training.heads import RawDecoder
from training.objectives import LossNormalisers, target_normaliser

# Rows (robot x token) per chunk: the chunk's [H, rows, 128] float32 activations (~4 MB) stay in
# the last-level cache; 4096 measured ~5 % faster than 2048 or 8192 at two threads (fewer Python
# iterations, GEMMs still cache-resident).
_CHUNK_TOKEN_ROWS = 4096


def _chunk_windows(n_robots: int, n_tokens: int) -> int:
    """Whole windows per chunk, so a chunk's common target is one slice ``target[b0:b1]``."""
    return max(1, _CHUNK_TOKEN_ROWS // (n_robots * n_tokens))


class _FusedTargetLoss(torch.autograd.Function):
    """Loss-with-eager-gradients node; see the module docstring. Inputs after ``ctx``:
    h[B,N,64], target[B,H,17,D], row_weight[B,N] (the loss scale of each receiver, 0 when
    inactive), the predictor parameters, then the raw decoder parameters (or none)."""

    @staticmethod
    def forward(ctx, h, target, row_weight, w_in, b_in, role, horizon, w_prev, w_out, b_out, *decoder):
        loss, grads = _forward_backward(h, target, row_weight, (w_in, b_in, role, horizon, w_prev, w_out, b_out),
                                        decoder, need_grad=True)
        ctx.save_for_backward(*grads)
        return loss

    @staticmethod
    def backward(ctx, grad_loss):
        grad_h, *grad_params = ctx.saved_tensors
        scaled = [g * grad_loss for g in grad_params]
        return (grad_h * grad_loss, None, None, *scaled)


def _forward_backward(h, target, row_weight, predictor_params, decoder_params, *, need_grad: bool):
    """Chunked predictor (+ decoder) forward, loss and (if ``need_grad``) all gradients.

    Returns (loss scalar, [grad_h, grad of every predictor parameter, of every decoder parameter])."""
    w_in, b_in, role, horizon, w_prev, w_out, b_out = predictor_params
    batch, n_robots, _ = h.shape
    n_horizons, n_tokens, token_dim = horizon.shape[0], role.shape[0], w_out.shape[0]
    hidden = w_in.shape[0]
    base_all = F.linear(h, w_in, b_in)  # [B, N, 128], once per robot
    step_bias = role.unsqueeze(0) + horizon.unsqueeze(1)  # [H, 17, 128]
    loss = h.new_zeros(())
    grads: list[torch.Tensor] = []
    if need_grad:
        grad_base = torch.empty_like(base_all)  # [B, N, 128]
        grad_step_bias = torch.zeros_like(step_bias)  # [H, 17, 128]
        grad_w_prev, grad_w_out, grad_b_out = torch.zeros_like(w_prev), torch.zeros_like(w_out), torch.zeros_like(b_out)
    per_chunk = min(batch, _chunk_windows(n_robots, n_tokens))
    # Chunk buffers are allocated once and reused: a fresh multi-MB tensor per chunk costs a page
    # fault per 4 kB on first touch, which made the first pass over each chunk ~20x slower.
    max_rows = per_chunk * n_robots
    act_buffer = torch.empty(n_horizons, max_rows * n_tokens, hidden, dtype=h.dtype)  # [H, C*17, 128]
    z_buffer = torch.empty(n_horizons, max_rows * n_tokens, token_dim, dtype=h.dtype)  # [H, C*17, 65]
    if need_grad:
        grad_z_buffer = torch.empty_like(z_buffer)  # [H, C*17, 65]
        grad_pre_buffer = torch.empty_like(act_buffer)  # [H, C*17, 128]
    decoder = _DecoderBuffers(decoder_params, n_horizons, max_rows * n_tokens, need_grad) if decoder_params else None
    for b0 in range(0, batch, per_chunk):
        b1 = min(batch, b0 + per_chunk)
        rows = (b1 - b0) * n_robots  # robots in the chunk
        base = base_all[b0:b1].reshape(rows, 1, hidden)  # [C, 1, 128]
        weight = row_weight[b0:b1]  # [Bc, N]
        all_active = bool((weight == weight.reshape(-1)[0]).all())
        # Both horizons' activations stay in the chunk buffer for the chunk's backward below.
        act = act_buffer[:, : rows * n_tokens].view(n_horizons, rows, n_tokens, hidden)  # [H, C, 17, 128]
        z = z_buffer[:, : rows * n_tokens]  # [H, C*17, 65]
        for step in range(n_horizons):
            pre = act[step]  # [C, 17, 128]
            torch.add(base, step_bias[step], out=pre)
            if step > 0:  # sg(Z_hat of the previous horizon) enters through W_prev
                pre.view(-1, hidden).addmm_(z[step - 1], w_prev.t())
            pre.relu_()
            torch.addmm(b_out, pre.view(-1, hidden), w_out.t(), out=z[step])  # [C*17, 65]
            prediction = z[step]
            if decoder is not None:
                prediction = decoder.forward(z[step], step)  # [C*17, 7]
            # Without a decoder the residual is written straight into the gradient buffer it becomes.
            into = (grad_z_buffer[step, : rows * n_tokens].view(b1 - b0, n_robots, -1)
                    if need_grad and decoder is None else None)
            diff = torch.sub(prediction.view(b1 - b0, n_robots, -1), target[b0:b1, step].reshape(b1 - b0, 1, -1),
                             out=into)  # [Bc, N, F]
            if all_active:
                scale = weight.reshape(-1)[0]
            else:
                diff.mul_(weight.sqrt().unsqueeze(-1))  # weight >= 0: rows enter as w * ||diff||^2
                scale = None
            flat = diff.view(-1)
            chunk_loss = torch.dot(flat, flat)
            loss += chunk_loss * scale if scale is not None else chunk_loss
            if need_grad:
                # d/dpred (w ||pred - t||^2) = 2 w (pred - t); diff already carries sqrt(w) when masked.
                diff.mul_(2.0 * scale if scale is not None else 2.0)
                if not all_active:
                    diff.mul_(weight.sqrt().unsqueeze(-1))
                if decoder is not None:
                    decoder.backward(diff.view(rows * n_tokens, -1), z[step], step,
                                     out=grad_z_buffer[step, : rows * n_tokens])
        if not need_grad:
            continue
        act_flat = act.view(n_horizons, -1, hidden)  # [H, C*17, 128]
        grad_pre = grad_pre_buffer[:, : rows * n_tokens]  # [H, C*17, 128]
        for step in range(n_horizons):
            grad_out = grad_z_buffer[step, : rows * n_tokens]  # [C*17, 65]
            grad_w_out.addmm_(grad_out.t(), act_flat[step])
            grad_b_out += grad_out.sum(dim=0)
            torch.mm(grad_out, w_out, out=grad_pre[step])  # [C*17, 128]
            torch.ops.aten.threshold_backward.grad_input(grad_pre[step], act_flat[step], 0.0,
                                                         grad_input=grad_pre[step])  # ReLU'
            if step > 0:
                grad_w_prev.addmm_(grad_pre[step].t(), z[step - 1])
        grad_pre = grad_pre.view(n_horizons, rows, n_tokens, hidden)  # [H, C, 17, 128]
        grad_step_bias += grad_pre.sum(dim=1)  # [H, 17, 128]
        # Sum the 17 tokens first (adjacent axis), then the horizons: a single strided (0, 2)
        # reduction was ~9x slower.
        grad_base[b0:b1] = grad_pre.sum(dim=2).sum(dim=0).view(b1 - b0, n_robots, hidden)
    if need_grad:
        flat_grad_base = grad_base.view(-1, hidden)  # [B*N, 128]
        grad_h = torch.mm(flat_grad_base, w_in).view_as(h)  # [B, N, 64]
        grad_w_in = torch.mm(flat_grad_base.t(), h.reshape(-1, h.shape[-1]))  # [128, 64]
        grad_b_in = flat_grad_base.sum(dim=0)
        grad_role, grad_horizon = grad_step_bias.sum(dim=0), grad_step_bias.sum(dim=1)  # [17, 128], [H, 128]
        grads = [grad_h, grad_w_in, grad_b_in, grad_role, grad_horizon, grad_w_prev, grad_w_out, grad_b_out,
                 *(decoder.parameter_grads() if decoder is not None else ())]
    return loss, grads


class _DecoderBuffers:
    """The Future-Recon raw decoder (per token [z 65, horizon one-hot] -> 128 GELU -> 7) inside the
    chunk loop, with its activations and gradient accumulators allocated once per call (fresh
    MB-sized temporaries per chunk page-fault on first touch) and its weights split once into the
    contiguous z-columns and the per-horizon one-hot bias."""

    def __init__(self, params, n_horizons: int, max_rows: int, need_grad: bool) -> None:
        w1, b1, w2, b2 = params
        self.token_dim = w1.shape[1] - n_horizons
        self.w1_z = w1[:, : self.token_dim].contiguous()  # [128, 65]
        self.bias = (b1.unsqueeze(0) + w1[:, self.token_dim :].t()).contiguous()  # [H, 128]
        self.w2, self.b2 = w2, b2
        hidden = w1.shape[0]
        self.pre = torch.empty(n_horizons, max_rows, hidden, dtype=w1.dtype)  # [H, R, 128]
        self.act = torch.empty_like(self.pre)  # [H, R, 128]
        self.out = torch.empty(max_rows, w2.shape[0], dtype=w1.dtype)  # [R, 7]
        if need_grad:
            self.grad_hidden = torch.empty(max_rows, hidden, dtype=w1.dtype)  # [R, 128]
            self.grad_w1_z = torch.zeros_like(self.w1_z)
            self.grad_bias = torch.zeros_like(self.bias)  # [H, 128]
            self.grad_w2, self.grad_b2 = torch.zeros_like(w2), torch.zeros_like(b2)

    def forward(self, z_step: torch.Tensor, step: int) -> torch.Tensor:
        """z[R, 65] of horizon ``step`` -> r[R, 7] (a view of a reused buffer)."""
        rows = z_step.shape[0]
        pre, act, out = self.pre[step, :rows], self.act[step, :rows], self.out[:rows]
        torch.addmm(self.bias[step], z_step, self.w1_z.t(), out=pre)  # [R, 128]
        torch.ops.aten.gelu.out(pre, out=act)
        return torch.addmm(self.b2, act, self.w2.t(), out=out)  # [R, 7]

    def backward(self, grad_r: torch.Tensor, z_step: torch.Tensor, step: int, *, out: torch.Tensor) -> None:
        """Accumulate the parameter gradients of horizon ``step``; write d loss / d z into ``out``."""
        rows = z_step.shape[0]
        pre, act, grad_hidden = self.pre[step, :rows], self.act[step, :rows], self.grad_hidden[:rows]
        self.grad_w2.addmm_(grad_r.t(), act)
        self.grad_b2 += grad_r.sum(dim=0)
        torch.mm(grad_r, self.w2, out=grad_hidden)  # [R, 128]
        torch.ops.aten.gelu_backward.grad_input(grad_hidden, pre, grad_input=grad_hidden)
        self.grad_w1_z.addmm_(grad_hidden.t(), z_step)
        self.grad_bias[step] += grad_hidden.sum(dim=0)
        torch.mm(grad_hidden, self.w1_z, out=out)  # [R, 65]

    def parameter_grads(self) -> list[torch.Tensor]:
        """Gradients of (w1, b1, w2, b2), reassembled from the split accumulators."""
        grad_w1 = torch.cat([self.grad_w1_z, self.grad_bias.t()], dim=1)  # [128, 65 + H]
        return [grad_w1, self.grad_bias.sum(dim=0), self.grad_w2, self.grad_b2]


def fused_target_loss(predictor: CollectivePredictor, h: torch.Tensor, target: torch.Tensor,
                      active_t: torch.Tensor, raw_decoder: RawDecoder | None = None,
                      normalisers: LossNormalisers | None = None) -> torch.Tensor:
    """L_CS (no decoder; target Z [B,H,17,65]) or L_FR (decoder; target R [B,H,17,7]) of the
    predictions ``predictor(h)``, h[B,N,64], receivers ``active_t[B,N]``; same value and gradients
    as ``training.objectives`` on the unfused predictor, with M_Z = max(1, H sum|V_t|) and
    D = 17 x token width (M_Z from ``normalisers`` when h is one shard of a batch). Gradients flow to
    h, the predictor and the decoder."""
    n_horizons = predictor.n_horizons
    if target.shape[0] != h.shape[0] or target.shape[1] != n_horizons:
        raise ValueError(f"target {tuple(target.shape)} does not match h {tuple(h.shape)} and {n_horizons} horizons")
    width = target.shape[-1] * target.shape[-2]
    m_z = target_normaliser(active_t, n_horizons, normalisers)
    row_weight = active_t.to(h.dtype) / (m_z * width)  # [B, N]
    predictor_params = (predictor.in_memory.weight, predictor.in_memory.bias, predictor.role_embedding,
                        predictor.horizon_embedding, predictor.in_previous.weight, predictor.trunk[1].weight,
                        predictor.trunk[1].bias)
    decoder_params = ()
    if raw_decoder is not None:
        decoder_params = (raw_decoder.net[0].weight, raw_decoder.net[0].bias, raw_decoder.net[2].weight,
                          raw_decoder.net[2].bias)
    target = target.detach().contiguous()
    if not torch.is_grad_enabled() or not any(t.requires_grad for t in (h, *predictor_params, *decoder_params)):
        with torch.no_grad():
            return _forward_backward(h, target, row_weight, predictor_params, decoder_params, need_grad=False)[0]
    return _FusedTargetLoss.apply(h, target, row_weight, *predictor_params, *decoder_params)


__all__ = ["fused_target_loss"]
