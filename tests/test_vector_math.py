"""training.vector_math: MKL's vector-math kernels are called once, serially, before any
multi-threaded torch work of training, evaluation or the shard workers.

The race it prevents shows in about 3 fresh processes in 100 (benchmarks/
check_first_call_determinism.py), too rarely for a test; these tests pin down what the warm-up
calls and that every multi-threaded entry point has called it before its first tensor op."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import training.predict as predict_module
import training.stage0 as stage0_module
import training.stage1 as stage1_module
from training.config import preset
from training.data_parallel import ShardedBatches
from training.vector_math import _VML_OPS, warm_up_vector_math

from conftest import SMOKE_TINY


@pytest.fixture
def cold():
    """The warm-up forgotten for the test, and really done again afterwards."""
    warm_up_vector_math.cache_clear()
    yield
    warm_up_vector_math.cache_clear()
    warm_up_vector_math()


def _warmed() -> bool:
    return warm_up_vector_math.cache_info().currsize == 1


def test_every_vml_op_is_called_once_per_float_type_on_a_serial_size(cold, monkeypatch):
    calls = []
    for name in _VML_OPS:
        real = getattr(torch, name)
        monkeypatch.setattr(torch, name, lambda x, _name=name, _real=real: calls.append((_name, str(x.dtype), x.numel())) or _real(x))
    assert warm_up_vector_math() == _VML_OPS
    assert sorted(calls) == sorted((name, dtype, 64) for name in _VML_OPS for dtype in ("torch.float32", "torch.float64"))
    assert {"exp", "tanh", "log", "sqrt", "erf"} <= set(_VML_OPS)  # what our models and losses use
    warm_up_vector_math()
    assert len(calls) == 2 * len(_VML_OPS)  # once per process


def test_the_warm_up_values_are_finite_in_every_domain(cold):
    x = torch.linspace(0.1, 0.9, 64)
    for name in _VML_OPS:
        assert torch.isfinite(getattr(torch, name)(x)).all(), name


def test_shard_workers_start_after_the_warm_up(cold):
    with ShardedBatches(2):
        assert _warmed()


def test_stage0_and_stage1_warm_up_before_their_precompute(cold, smoke_stage0, tmp_path, monkeypatch):
    _, dataset, stage0_result = smoke_stage0
    seen = []
    for module in (stage0_module, stage1_module):
        real = module.build_window_set
        monkeypatch.setattr(module, "build_window_set", lambda *a, _real=real, **k: seen.append(_warmed()) or _real(*a, **k))
    stage0_module.train_stage0(preset("smoke", "stage0").replace(epochs=1, **SMOKE_TINY), dataset,
                               tmp_path / "s0", progress=False)
    assert seen and all(seen)
    warm_up_vector_math.cache_clear()
    seen.clear()
    cfg = preset("smoke", "stage1").replace(epochs=1, **SMOKE_TINY)
    stage1_module.train_stage1(cfg, dataset, stage0_result.checkpoint, tmp_path / "s1", progress=False, workers=1)
    assert seen and all(seen)


def test_prediction_warms_up_before_its_first_tensor_op(cold, smoke_stage0, monkeypatch):
    from agents import Agent, AgentConfig

    _, dataset, _ = smoke_stage0
    seen = []
    real = predict_module.episode_observations
    monkeypatch.setattr(predict_module, "episode_observations", lambda ep: seen.append(_warmed()) or real(ep))
    episode = dataset.split("train").load(0)
    predictions = predict_module.predict_episode(Agent(AgentConfig()), episode, stride=8)
    assert seen == [True] and np.isfinite(predictions.z_hat).all()
