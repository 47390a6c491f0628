"""Stage-1 ``matmul_precision``: float32 (the paper's, default) or bfloat16 GEMM inputs, applied to
the training steps only, restored afterwards, recorded in the config, refused where unsupported."""
from __future__ import annotations

import json

import pytest
import torch

from training import precision
from training.checkpointing import CheckpointError
from training.config import ConfigError, Stage1Config, config_from_dict, preset
from training.precision import bfloat16_matmuls_supported, matmul_precision
from training.stage1 import train_stage1

from conftest import SMOKE_TINY

needs_bf16 = pytest.mark.skipif(not bfloat16_matmuls_supported(), reason="this CPU has no bfloat16 matmuls")


def _product() -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(0)
    return torch.randn(300, 128, generator=generator), torch.randn(128, 65, generator=generator)


def _relative_error(value: torch.Tensor, reference: torch.Tensor) -> float:
    return float((value - reference).abs().max() / reference.abs().max())


def test_the_config_field_defaults_to_float32_and_refuses_other_values():
    assert Stage1Config().matmul_precision == "float32"
    assert preset("paper", "stage1").matmul_precision == "float32"
    assert Stage1Config().with_overrides(["matmul_precision=bfloat16"]).matmul_precision == "bfloat16"
    for bad in ("float16", "bf16", ""):
        with pytest.raises(ConfigError, match="matmul_precision must be one of float32, bfloat16"):
            Stage1Config().replace(matmul_precision=bad)
    saved = {"stage": "stage1", **Stage1Config().to_dict()}
    del saved["matmul_precision"]  # a config written before the field existed
    assert config_from_dict(saved).matmul_precision == "float32"


def test_float32_blocks_leave_results_bitwise_unchanged_and_override_an_outer_bfloat16():
    a, b = _product()
    reference = a @ b
    with matmul_precision("float32"):
        assert torch.equal(a @ b, reference)
    backend = torch.backends.mkldnn.matmul
    previous = backend.fp32_precision
    backend.fp32_precision = "bf16"
    try:
        with matmul_precision("float32"):
            assert torch.equal(a @ b, reference)
        assert backend.fp32_precision == "bf16"
    finally:
        backend.fp32_precision = previous


@needs_bf16
def test_bfloat16_rounds_the_inputs_only_inside_the_block_and_restores_on_error():
    a, b = _product()
    reference = a @ b
    previous = torch.backends.mkldnn.matmul.fp32_precision
    with pytest.raises(RuntimeError, match="boom"):
        with matmul_precision("bfloat16"):
            inside = a @ b
            raise RuntimeError("boom")
    # bfloat16 inputs (8-bit mantissa, float32 accumulation): visibly not float32, still close.
    assert 1e-4 < _relative_error(inside, reference) < 1e-2
    assert torch.backends.mkldnn.matmul.fp32_precision == previous
    assert torch.equal(a @ b, reference)


def test_bfloat16_is_refused_in_one_line_where_the_cpu_lacks_it(monkeypatch, smoke_stage0, tmp_path):
    monkeypatch.setattr(precision, "bfloat16_matmuls_supported", lambda: False)
    with pytest.raises(ConfigError, match="needs a CPU with bfloat16 matmuls") as info:
        with matmul_precision("bfloat16"):
            pass
    assert "\n" not in str(info.value)
    _, dataset, stage0 = smoke_stage0
    cfg = preset("smoke", "stage1").replace(epochs=1, matmul_precision="bfloat16", **SMOKE_TINY)
    with pytest.raises(ConfigError, match="needs a CPU"):
        train_stage1(cfg, dataset, stage0.checkpoint, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()  # refused before anything was written


@needs_bf16
def test_a_bfloat16_smoke_run_trains_records_its_precision_and_restores_float32(smoke_stage0, tmp_path):
    _, dataset, stage0 = smoke_stage0
    base = preset("smoke", "stage1").replace(method="future-recon", seed=2, epochs=2, **SMOKE_TINY)
    previous = torch.backends.mkldnn.matmul.fp32_precision
    logs, weights = {}, {}
    for name in ("float32", "bfloat16"):
        run = tmp_path / name
        train_stage1(base.replace(matmul_precision=name), dataset, stage0.checkpoint, run, progress=False)
        assert json.loads((run / "config.json").read_text())["config"]["matmul_precision"] == name
        assert torch.load(run / "deploy.pt", weights_only=True)["meta"]["training_config"]["matmul_precision"] == name
        logs[name] = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
        weights[name] = torch.load(run / "deploy.pt", weights_only=True)["state_dict"]
        assert torch.backends.mkldnn.matmul.fp32_precision == previous
    # It took effect (other weights), and it trains the same model to bfloat16 rounding.
    assert any(not torch.equal(weights["float32"][k], weights["bfloat16"][k]) for k in weights["float32"])
    for exact, rounded in zip(logs["float32"], logs["bfloat16"]):
        assert rounded["train_loss"] == pytest.approx(exact["train_loss"], rel=2e-2)
        assert rounded["selection_loss"] == pytest.approx(exact["selection_loss"], rel=2e-2)


def test_a_run_from_before_the_field_resumes_as_float32_and_refuses_bfloat16(monkeypatch, smoke_stage0, tmp_path):
    _, dataset, stage0 = smoke_stage0
    cfg = preset("smoke", "stage1").replace(epochs=1, **SMOKE_TINY)
    run = tmp_path / "run"
    train_stage1(cfg, dataset, stage0.checkpoint, run, progress=False)
    last = torch.load(run / "last.pt", weights_only=False)
    del last["config"]["matmul_precision"]  # as a checkpoint written before the field existed
    torch.save(last, run / "last.pt")
    assert "already finished" in train_stage1(cfg, dataset, stage0.checkpoint, run, progress=False).summary
    monkeypatch.setattr(precision, "bfloat16_matmuls_supported", lambda: True)  # so the resume check decides
    with pytest.raises(CheckpointError, match="differs in: matmul_precision"):
        train_stage1(cfg.replace(matmul_precision="bfloat16"), dataset, stage0.checkpoint, run, progress=False)
