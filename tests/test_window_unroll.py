"""The hand-fused whole-window GRU unroll (agents.window_unroll) against autograd references."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from agents import Agent
from agents.memory import normalized_adjacency
from agents.unroll import unroll_window_embedded, unroll_window_embedded_reference
from agents.window_unroll import _WindowUnroll, window_unroll


pytestmark = pytest.mark.usefixtures("single_thread")


def _window(batch: int, steps: int, n: int, latent: int, seed: int, dtype=torch.float32):
    """e[B,T,N,latent], active[B,T,N] with dropouts, row-normalised adjacency between active robots;
    robot 0 never has a neighbour (its mean must be exactly 0)."""
    g = torch.Generator().manual_seed(seed)
    e = torch.randn(batch, steps, n, latent, generator=g, dtype=dtype)  # [B, T, N, latent]
    active = torch.rand(batch, steps, n, generator=g) > 0.2  # [B, T, N]
    active[0, -1, 1] = False  # at least one dropout
    upper = torch.triu(torch.rand(batch, steps, n, n, generator=g) < 0.6, diagonal=1)
    adj = (upper | upper.transpose(-1, -2)) & active[..., :, None] & active[..., None, :]  # [B, T, N, N]
    adj[..., 0, :] = False
    adj[..., :, 0] = False
    return e, active, normalized_adjacency(adj).to(dtype)


def _naive_unroll(cell: nn.GRUCell, e, active, norm_adj):
    """Textbook per-frame loop through nn.GRUCell itself: h' = GRUCell([e, A h], h) * active."""
    batch, steps, n, _ = e.shape
    h = e.new_zeros(batch, n, cell.hidden_size)  # [B, N, H]
    for t in range(steps):
        nbar = norm_adj[:, t] @ h  # [B, N, H]
        x = torch.cat((e[:, t], nbar), dim=-1).reshape(batch * n, -1)  # [B*N, latent + H]
        h = cell(x, h.reshape(batch * n, -1)).reshape(batch, n, -1) * active[:, t, :, None]
    return h


def _small_cell(latent: int, hidden: int, seed: int) -> nn.GRUCell:
    torch.manual_seed(seed)  # nn.GRUCell draws its init from the global generator
    return nn.GRUCell(latent + hidden, hidden).double()


def test_gradcheck_float64_small_window():
    latent, hidden = 4, 3
    cell = _small_cell(latent, hidden, seed=0)
    e, active, adj = _window(batch=2, steps=4, n=3, latent=latent, seed=1, dtype=torch.float64)
    assert not bool(active.all()) and float(adj[..., 0, :].abs().sum()) == 0.0
    e.requires_grad_(True)
    params = (cell.weight_ih, cell.bias_ih, cell.weight_hh, cell.bias_hh)

    def unroll(e_, w_ih, b_ih, w_hh, b_hh):
        steps, rows = e_.shape[1], e_.shape[0] * e_.shape[2]
        e_tm = e_.transpose(0, 1).reshape(steps, rows, latent)  # [T, M, latent]
        keep = active.transpose(0, 1).reshape(steps, rows, 1).to(e_.dtype)  # [T, M, 1]
        return _WindowUnroll.apply(e_tm, keep, adj.transpose(0, 1).contiguous(), w_ih, b_ih, w_hh, b_hh)

    assert torch.autograd.gradcheck(unroll, (e, *params), eps=1e-6, atol=1e-7, rtol=1e-5)
    h = window_unroll(e, active, adj, cell)
    torch.testing.assert_close(h, _naive_unroll(cell, e, active, adj), rtol=0, atol=1e-12)


def test_matches_the_per_frame_reference_in_float32():
    agent = Agent(seed=3)
    e, active, adj = _window(batch=8, steps=16, n=10, latent=64, seed=2)
    params = list(agent.memory.parameters())
    results = []
    for unroll in (unroll_window_embedded, unroll_window_embedded_reference):
        e_leaf = e.clone().requires_grad_(True)
        h = unroll(agent, e_leaf, active, adj)  # [B, N, 64]
        grads = torch.autograd.grad(h.square().sum(), params + [e_leaf])
        results.append((h, *grads))
    for fast, ref in zip(*results):
        fast, ref = fast.detach(), ref.detach()
        assert fast.shape == ref.shape
        scale = max(1.0, float(ref.abs().max()))
        assert float((fast - ref).abs().max()) <= 1e-5 * scale
    with torch.no_grad():  # and both equal nn.GRUCell itself
        naive = _naive_unroll(agent.memory.cell, e, active, adj)
    assert float((results[0][0].detach() - naive).abs().max()) <= 1e-5


def test_frozen_embeddings_and_frozen_parameters():
    agent = Agent(seed=4)
    e, active, adj = _window(batch=3, steps=5, n=6, latent=64, seed=5)
    cell = agent.memory.cell
    h = unroll_window_embedded(agent, e, active, adj)  # e.requires_grad is False
    grads = torch.autograd.grad(h.square().sum(), list(cell.parameters()))
    h_ref = unroll_window_embedded_reference(agent, e, active, adj)
    grads_ref = torch.autograd.grad(h_ref.square().sum(), list(cell.parameters()))
    for fast, ref in zip(grads, grads_ref):
        torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-6)
    # Only W_ih trainable: the other parameters get no gradient, W_ih still the right one.
    for param in (cell.bias_ih, cell.weight_hh, cell.bias_hh):
        param.requires_grad_(False)
    h = unroll_window_embedded(agent, e, active, adj)
    (grad_w,) = torch.autograd.grad(h.square().sum(), [cell.weight_ih])
    torch.testing.assert_close(grad_w, grads_ref[0], rtol=1e-5, atol=1e-6)


def test_no_grad_path_equals_the_grad_path_and_saves_nothing(monkeypatch):
    agent = Agent(seed=6)
    e, active, adj = _window(batch=4, steps=16, n=7, latent=64, seed=7)
    h_grad = unroll_window_embedded(agent, e, active, adj)
    assert h_grad.grad_fn is not None

    def refuse(*args, **kwargs):
        raise AssertionError("the autograd node must not run under torch.no_grad")

    monkeypatch.setattr(_WindowUnroll, "apply", refuse)
    with torch.no_grad():
        h_eval = unroll_window_embedded(agent, e, active, adj)
    assert h_eval.grad_fn is None
    assert torch.equal(h_eval, h_grad.detach())
    # Nothing requiring grad (frozen agent, frozen e) also takes the inference path.
    for param in agent.parameters():
        param.requires_grad_(False)
    assert torch.equal(unroll_window_embedded(agent, e, active, adj), h_eval)


def test_single_frame_window():
    agent = Agent(seed=8)
    e, active, adj = _window(batch=2, steps=1, n=4, latent=64, seed=9)
    cell = agent.memory.cell
    params = [cell.weight_ih, cell.bias_ih, cell.weight_hh, cell.bias_hh]
    h = unroll_window_embedded(agent, e, active, adj)
    h_ref = unroll_window_embedded_reference(agent, e, active, adj)
    torch.testing.assert_close(h, h_ref, rtol=0, atol=1e-6)
    grads = torch.autograd.grad(h.square().sum(), params)
    grads_ref = torch.autograd.grad(h_ref.square().sum(), params, allow_unused=True)
    assert grads_ref[2] is None  # h_0 = 0: the reference never touches W_hh in one frame ...
    assert float(grads[2].abs().sum()) == 0.0  # ... the fused node returns an exact zero gradient
    for index in (0, 1, 3):
        torch.testing.assert_close(grads[index], grads_ref[index], rtol=1e-5, atol=1e-6)


def test_bad_inputs_are_rejected_with_one_clear_error():
    agent = Agent(seed=10)
    e, active, adj = _window(batch=2, steps=3, n=4, latent=64, seed=11)
    with pytest.raises(ValueError, match="row-normalised"):
        unroll_window_embedded(agent, e, active, adj > 0)
    with pytest.raises(ValueError, match="active"):
        unroll_window_embedded(agent, e, active[:, :2], adj)
    with pytest.raises(ValueError, match="adjacency"):
        unroll_window_embedded(agent, e, active, adj[:, :2])
