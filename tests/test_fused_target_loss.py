"""The fused predictor + target loss equals the plain autograd reference, values and gradients."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from agents import AgentConfig
from training import fused_target_loss as fused_module
from training.fused_target_loss import fused_target_loss
from training.objectives import ObjectiveConfig, collective_state_loss, future_recon_loss
from training.stage1 import Stage1Model, batch_losses
from training.windows import SizeGroup, WindowSet, row_normalised_adjacency, window_end_frames


def _trainable(model: Stage1Model, h: torch.Tensor) -> list[torch.Tensor]:
    params = list(model.agent.predictor.parameters())
    if model.raw_decoder is not None:
        params += list(model.raw_decoder.parameters())
    return [h, *params]


def _reference(model: Stage1Model, h, target, active):
    z_hat = model.agent.predict_collective(h)  # [B, N, H, 17, 65]
    if model.raw_decoder is None:
        return collective_state_loss(z_hat, target, active)
    return future_recon_loss(model.raw_decoder(z_hat), target, active)


@pytest.mark.parametrize("method", ["cs-jepa", "future-recon"])
@pytest.mark.parametrize("batch,n_robots", [(37, 10), (5, 3), (1, 1)])
def test_fused_loss_and_gradients_match_the_reference(method, batch, n_robots):
    generator = torch.Generator().manual_seed(batch * 100 + n_robots)
    model = Stage1Model(AgentConfig(), method, seed=3)
    width = 65 if method == "cs-jepa" else 7
    h = torch.randn(batch, n_robots, 64, generator=generator).requires_grad_(True)
    target = torch.randn(batch, 2, 17, width, generator=generator)
    active = torch.rand(batch, n_robots, generator=generator) > 0.25  # some receivers inactive
    active[0] = True
    params = _trainable(model, h)
    expected = _reference(model, h, target, active)
    expected_grads = torch.autograd.grad(expected, params)
    value = fused_target_loss(model.agent.predictor, h, target, active, model.raw_decoder)
    grads = torch.autograd.grad(value * 2.5, params)  # the upstream gradient must scale everything
    assert torch.allclose(value, expected, rtol=1e-5, atol=1e-7)
    for reference, got in zip(expected_grads, grads):
        assert torch.allclose(got, 2.5 * reference, rtol=1e-4, atol=1e-8 + 1e-5 * float(reference.abs().max()))


def test_fused_loss_chunk_boundaries_do_not_change_the_result(monkeypatch):
    model = Stage1Model(AgentConfig(), "cs-jepa", seed=0)
    generator = torch.Generator().manual_seed(7)
    h = torch.randn(23, 6, 64, generator=generator)
    target = torch.randn(23, 2, 17, 65, generator=generator)
    active = torch.rand(23, 6, generator=generator) > 0.3
    with torch.no_grad():
        whole = fused_target_loss(model.agent.predictor, h, target, active)
        monkeypatch.setattr(fused_module, "_CHUNK_TOKEN_ROWS", 17 * 6 * 4)  # 4 windows per chunk, last one ragged
        chunked = fused_target_loss(model.agent.predictor, h, target, active)
        reference = _reference(model, h, target, active)
    assert torch.allclose(whole, chunked, rtol=1e-6) and torch.allclose(whole, reference, rtol=1e-5)


def test_fused_loss_with_no_active_receiver_is_zero_with_zero_gradients():
    model = Stage1Model(AgentConfig(), "future-recon", seed=0)
    h = torch.randn(4, 5, 64, requires_grad=True)
    loss = fused_target_loss(model.agent.predictor, h, torch.randn(4, 2, 17, 7), torch.zeros(4, 5, dtype=torch.bool),
                             model.raw_decoder)
    loss.backward()
    assert float(loss.detach()) == 0.0 and float(h.grad.abs().max()) == 0.0


def test_fused_loss_rejects_a_target_of_the_wrong_shape():
    model = Stage1Model(AgentConfig(), "cs-jepa", seed=0)
    with pytest.raises(ValueError, match="does not match"):
        fused_target_loss(model.agent.predictor, torch.randn(4, 5, 64), torch.randn(3, 2, 17, 65),
                          torch.ones(4, 5, dtype=torch.bool))


def _window_set(n_robots: int, width: int, seed: int) -> WindowSet:
    generator = torch.Generator().manual_seed(seed)
    frames, episodes = 30, 2
    adjacency = torch.rand(episodes, frames, n_robots, n_robots, generator=generator) > 0.6
    active = torch.rand(episodes, frames, n_robots, generator=generator) > 0.1
    arrays = {
        "e": torch.randn(episodes, frames, n_robots, 64, generator=generator),
        "active": active,
        "adjacency": torch.from_numpy(row_normalised_adjacency(adjacency.numpy())),
        "target": torch.randn(episodes, frames, 17, width, generator=generator),
    }
    ends = window_end_frames(frames)
    group = SizeGroup(n_robots, arrays, np.repeat(np.arange(episodes), len(ends)), np.tile(ends, episodes))
    return WindowSet({n_robots: group}, 16, (2, 4))


@pytest.mark.parametrize("method", ["cs-jepa", "future-recon"])
def test_fused_batch_losses_match_the_unfused_training_step(method):
    windows = _window_set(7, 65 if method == "cs-jepa" else 7, seed=11)
    ids = np.arange(windows.groups[7].n_windows)
    grads = []
    for fused in (True, False):
        model = Stage1Model(AgentConfig(), method, seed=2)
        model.agent.encoder.requires_grad_(False)
        losses = batch_losses(model, windows, 7, ids, ObjectiveConfig(), fused=fused)
        losses["total"].backward()
        grads.append((losses, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}))
    (fused_losses, fused_grads), (plain_losses, plain_grads) = grads
    for key in ("total", "target", "anchor"):
        assert torch.allclose(fused_losses[key], plain_losses[key], rtol=1e-5), key
    assert fused_grads.keys() == plain_grads.keys()
    for name, value in plain_grads.items():
        assert torch.allclose(fused_grads[name], value, rtol=1e-4, atol=1e-5 * float(value.abs().max()) + 1e-9), name
