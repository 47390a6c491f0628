"""The training targets and batch order, checked against independent computations: the
Future-Recon raw field of the active robots, the paper's anchor sigma, sizes interleaved."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from training.data import open_dataset

def test_epoch_batch_order_mixes_the_sizes():
    """The batch order itself is shuffled (not all N=10 batches, then all N=18)."""
    from training.windows import epoch_batches

    batches = epoch_batches({10: 181 * 30, 18: 181 * 20}, batch_size=256, seed=7, epoch=0)
    sizes = [n for n, _ in batches]
    assert sizes != sorted(sizes) and sizes != sorted(sizes, reverse=True)
    switches = sum(a != b for a, b in zip(sizes, sizes[1:]))
    assert switches >= 5, sizes  # a random interleaving of 22 + 15 batches switches ~17 times


def test_anchor_weights_use_the_papers_sigma_0_22():
    """A literal 0.22 (the paper's sigma), not the module's own constant, decides the anchor masses."""
    from training.tokenizer import SIGMA, tokenize

    assert SIGMA == 0.22
    emb = torch.tensor([[1.0]])
    pos = torch.tensor([[0.125, 0.125]])  # on anchor 0
    z = tokenize(emb, pos, torch.tensor([True]))
    d2 = (0.375 - 0.125) ** 2  # to anchor 1 (x + 0.25)
    assert float(z[1, -1]) == pytest.approx(1.0)
    assert float(z[2, -1]) == pytest.approx(math.exp(-d2 / (2 * 0.22 ** 2)), rel=1e-5)
    assert float(z[16, -1]) == pytest.approx(math.exp(-2 * 0.75 ** 2 / (2 * 0.22 ** 2)), rel=1e-4)


def test_future_recon_target_is_the_raw_field_of_active_robots_only(smoke_data_dir):
    """The Future-Recon target is the raw field (x, y, vx, vy, qx, qy + mass) of the active robots only:
    an inactive robot must not enter as zeros at the origin, and no channel may be swapped."""
    from agents import Agent
    from physics_server.observation import build_observation
    from training.stage1 import _episode_arrays

    episode = open_dataset(smoke_data_dir).split("train").load(0)
    active = np.array(episode.active, dtype=bool)
    active[:, 0] = False  # robot 0 drops out for the whole episode
    active[10:20, 1] = False
    stub = dataclasses.replace(episode, active=active)
    obs = np.asarray(build_observation(episode.positions, episode.velocities, episode.task_vectors, active),
                     dtype=np.float32)  # [T, N, 10], inactive rows zero
    agent = Agent(seed=0)
    out = _episode_arrays(agent.encoder, agent.encoder, "future-recon")(stub, obs)
    target = out["target"]  # [T, 17, 7]
    assert target.shape == (episode.n_steps, 17, 7)
    raw = np.concatenate([np.asarray(episode.positions), np.asarray(episode.velocities),
                          np.asarray(episode.task_vectors)], axis=-1)  # [T, N, 6] x, y, vx, vy, qx, qy
    for t in (0, 12, 30):
        rows = raw[t, active[t]].astype(np.float64)  # active robots only
        np.testing.assert_allclose(target[t, 0, :6], rows.mean(axis=0), rtol=1e-5, atol=1e-6)
        assert target[t, 0, 6] == pytest.approx(1.0)
        xy = rows[:, :2]
        centres = (np.arange(4) + 0.5) / 4
        anchors = np.array([(x, y) for y in centres for x in centres])  # x fastest
        w = np.exp(-((xy[:, None, :] - anchors[None]) ** 2).sum(-1) / (2 * 0.22 ** 2))  # [|V|, 16]
        np.testing.assert_allclose(target[t, 1:, 6], w.sum(0) / len(rows), rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(target[t, 1:, :6], (w.T @ rows) / w.sum(0)[:, None], rtol=1e-4, atol=1e-6)

