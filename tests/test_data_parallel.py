"""Data-parallel batch gradients: shards normalised by the whole batch give the batch's losses and
gradients, deterministically, on workers with one intra-op thread each."""
from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from agents import AgentConfig
from training.config import preset
from training.data_parallel import ShardedBatches
from training.objectives import ObjectiveConfig
from training.stage1 import Stage1Model, batch_gradients, batch_losses, batch_normalisers, train_stage1

from conftest import SMOKE_TINY
from test_fused_target_loss import _window_set

N_ROBOTS = 7


def _gradients(method: str, workers: int, ids: np.ndarray, windows) -> tuple[dict[str, float], dict[str, torch.Tensor]]:
    model = Stage1Model(AgentConfig(), method, seed=4)
    model.agent.encoder.requires_grad_(False)
    with ShardedBatches(workers) as shards:
        losses = batch_gradients(model, windows, N_ROBOTS, ids, ObjectiveConfig(), shards)
    return losses, {name: p.grad for name, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("method", ["cs-jepa", "future-recon"])
def test_shards_give_the_whole_batch_loss_and_gradient(method):
    windows = _window_set(N_ROBOTS, 65 if method == "cs-jepa" else 7, seed=5)
    ids = np.arange(windows.groups[N_ROBOTS].n_windows)[::2]  # 15 windows, some receivers inactive
    # The reference: the plain step, one autograd graph over the whole batch.
    model = Stage1Model(AgentConfig(), method, seed=4)
    model.agent.encoder.requires_grad_(False)
    reference = batch_losses(model, windows, N_ROBOTS, ids, ObjectiveConfig())
    reference["total"].backward()
    reference_grads = {name: p.grad for name, p in model.named_parameters() if p.grad is not None}
    for workers in (1, 2, 3, 40):  # 40 > batch: one window per shard
        losses, grads = _gradients(method, workers, ids, windows)
        for key in ("total", "target", "anchor"):
            assert losses[key] == pytest.approx(float(reference[key].detach()), rel=1e-5), (workers, key)
        assert grads.keys() == reference_grads.keys()
        for name, value in reference_grads.items():
            assert torch.allclose(grads[name], value, rtol=1e-4, atol=1e-5 * float(value.abs().max())), (workers, name)


def test_one_worker_is_the_plain_step_bitwise():
    windows = _window_set(N_ROBOTS, 65, seed=6)
    ids = np.arange(windows.groups[N_ROBOTS].n_windows)
    model = Stage1Model(AgentConfig(), "cs-jepa", seed=4)
    model.agent.encoder.requires_grad_(False)
    reference = batch_losses(model, windows, N_ROBOTS, ids, ObjectiveConfig())
    reference["total"].backward()
    losses, grads = _gradients("cs-jepa", 1, ids, windows)
    assert losses["total"] == float(reference["total"].detach())
    assert all(torch.equal(grads[name], p.grad) for name, p in model.named_parameters() if p.grad is not None)


def test_two_workers_are_deterministic():
    windows = _window_set(N_ROBOTS, 7, seed=7)
    ids = np.arange(windows.groups[N_ROBOTS].n_windows)
    (losses_a, grads_a), (losses_b, grads_b) = (_gradients("future-recon", 2, ids, windows) for _ in range(2))
    assert losses_a == losses_b
    assert all(torch.equal(grads_a[name], grads_b[name]) for name in grads_a)


def test_a_shard_normalised_alone_would_count_its_windows_twice():
    """Why the whole batch's normalisers: each half normalised by its own M_Z, M_e has the size of
    the whole batch's loss, so the shards would sum to ~2x it."""
    windows = _window_set(N_ROBOTS, 65, seed=8)
    ids = np.arange(windows.groups[N_ROBOTS].n_windows)
    model = Stage1Model(AgentConfig(), "cs-jepa", seed=4)
    whole = batch_normalisers(windows, N_ROBOTS, ids)
    halves = np.array_split(ids, 2)
    with torch.no_grad():
        batch = float(batch_losses(model, windows, N_ROBOTS, ids, ObjectiveConfig())["total"])
        shared = sum(float(batch_losses(model, windows, N_ROBOTS, half, ObjectiveConfig(), normalisers=whole)["total"])
                     for half in halves)
        alone = sum(float(batch_losses(model, windows, N_ROBOTS, half, ObjectiveConfig())["total"]) for half in halves)
    assert shared == pytest.approx(batch, rel=1e-6)
    assert alone == pytest.approx(2 * batch, rel=0.2)


def test_workers_run_side_by_side_on_one_intra_op_thread_each_and_the_callers_count_is_kept():
    seen: dict[str, int] = {}
    both_running = threading.Barrier(2, timeout=30)  # broken (an error) unless the shards overlap

    def shard_loss(part: np.ndarray) -> dict[str, torch.Tensor]:
        seen[threading.current_thread().name] = torch.get_num_threads()
        both_running.wait()
        return {"total": (weight * float(len(part))).sum()}

    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        weight = torch.nn.Parameter(torch.ones(3))
        with ShardedBatches(2) as shards:
            losses = shards.gradients(shard_loss, np.arange(10), [weight])
            assert torch.get_num_threads() == 2
        assert torch.get_num_threads() == 2
        later: list[int] = []  # a thread started after close inherits the caller's count, not the workers' 1
        thread = threading.Thread(target=lambda: later.append(torch.get_num_threads()))
        thread.start()
        thread.join()
        assert later == [2]
    finally:
        torch.set_num_threads(previous)
    assert losses == {"total": 30.0}
    assert torch.equal(weight.grad, torch.full((3,), 10.0))
    assert len(seen) == 2 and all(name.startswith("shard") for name in seen) and set(seen.values()) == {1}


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="workers must be >= 1"):
        ShardedBatches(0)
    with ShardedBatches(2) as shards:
        with pytest.raises(ValueError, match="empty batch"):
            shards.shards(np.arange(0))
        assert [len(part) for part in shards.shards(np.arange(1))] == [1]
        assert [list(part) for part in shards.shards(np.arange(5))] == [[0, 1, 2], [3, 4]]


def test_stage1_training_on_two_workers_is_repeatable_and_matches_one_worker(smoke_stage0, tmp_path):
    """The whole loop on the sharded path (CI's default at two cores; local runs at one thread
    would otherwise never take it): same weights twice, and the one-worker weights to rounding."""
    _, dataset, stage0_result = smoke_stage0
    cfg = preset("smoke", "stage1").replace(method="future-recon", seed=3, epochs=2, **SMOKE_TINY)
    states = {}
    for name, workers in (("two_a", 2), ("two_b", 2), ("one", 1)):
        train_stage1(cfg, dataset, stage0_result.checkpoint, tmp_path / name, progress=False, workers=workers)
        states[name] = torch.load(tmp_path / name / "deploy.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(states["two_a"][key], states["two_b"][key]) for key in states["one"])
    for key, value in states["one"].items():
        assert torch.allclose(states["two_a"][key], value, rtol=1e-3, atol=1e-5), key
