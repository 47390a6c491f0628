"""Stage-1 checkpoint selection and the training loop's seeding, with the selection losses
forced: smoke losses fall every epoch, so without forcing them "best" and "last" coincide and a
bug that deploys the last epoch (or forgets the best one on resume) would go unnoticed."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

import training.checkpointing as checkpointing
import training.stage1 as stage1_module
from agents import Agent
from training.checkpointing import load_checkpoint, seed_global_rngs
from training.config import preset
from training.stage1 import train_stage1
from training.windows import WindowSet

from conftest import SMOKE_TINY as TINY


def _cfg(**changes):
    return preset("smoke", "stage1").replace(**{"method": "cs-jepa", "seed": 1, **TINY, **changes})


def _force_selection_totals(monkeypatch, totals):
    """The selection pass runs as usual, but reports ``totals`` (one per epoch) as its loss."""
    real, forced = stage1_module.evaluate_split_loss, iter(totals)

    def forced_loss(batch_loss, batches):
        return {**real(batch_loss, batches), "total": next(forced)}

    monkeypatch.setattr(stage1_module, "evaluate_split_loss", forced_loss)


def _assert_deployed_epoch(run, epoch):
    best = load_checkpoint(run / "best.pt", "stage1")
    assert best["epoch"] == epoch and Agent.load_meta(run / "deploy.pt")["epoch"] == epoch
    deployed = torch.load(run / "deploy.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(value, best["state"]["model"]["agent." + key]) for key, value in deployed.items())


def test_best_and_deploy_hold_the_lowest_selection_epoch_not_the_last(smoke_stage0, tmp_path, monkeypatch):
    _, dataset, stage0_result = smoke_stage0
    stage0 = stage0_result.checkpoint
    _force_selection_totals(monkeypatch, [2.0, 1.0, 3.0])
    result = train_stage1(_cfg(epochs=3), dataset, stage0, tmp_path / "run", progress=False)
    assert result.best_epoch == 1
    _assert_deployed_epoch(tmp_path / "run", 1)


class _Killed(Exception):
    pass


def test_a_resumed_run_keeps_the_best_epoch_of_before_the_crash(smoke_stage0, tmp_path, monkeypatch):
    _, dataset, stage0_result = smoke_stage0
    stage0 = stage0_result.checkpoint
    _force_selection_totals(monkeypatch, [1.0, 2.0])

    def crash_in_epoch_1(kill_at, epoch, batch):
        if (epoch, batch) == (1, 0):
            raise _Killed

    monkeypatch.setattr(checkpointing, "maybe_kill", crash_in_epoch_1)  # train_pass calls it
    with pytest.raises(_Killed):
        train_stage1(_cfg(epochs=2), dataset, stage0, tmp_path / "run", progress=False)
    monkeypatch.setattr(checkpointing, "maybe_kill", lambda *args: None)
    result = train_stage1(_cfg(epochs=2), dataset, stage0, tmp_path / "run", progress=False)
    assert result.epochs_run == 1 and result.best_epoch == 0
    _assert_deployed_epoch(tmp_path / "run", 0)


def test_training_batches_are_drawn_from_the_run_seed_and_the_epoch(smoke_stage0, tmp_path, monkeypatch):
    _, dataset, stage0_result = smoke_stage0
    stage0 = stage0_result.checkpoint
    calls, real = [], WindowSet.batches

    def spy(self, batch_size, seed, epoch):
        calls.append((batch_size, seed, epoch))
        return real(self, batch_size, seed, epoch)

    monkeypatch.setattr(WindowSet, "batches", spy)
    train_stage1(_cfg(epochs=2, seed=7), dataset, stage0, tmp_path / "run", progress=False)
    assert calls == [(32, 7, 0), (32, 7, 1)]


def test_seed_global_rngs_fixes_every_global_stream():
    seed_global_rngs(5)
    torch_state, numpy_state, python_state = torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate()
    torch.rand(3), np.random.rand(3), random.random()
    seed_global_rngs(5)
    assert torch.equal(torch_state, torch.get_rng_state()) and np.array_equal(numpy_state, np.random.get_state()[1])
    assert random.getstate() == python_state
    seed_global_rngs(6)
    assert not np.array_equal(numpy_state, np.random.get_state()[1])
