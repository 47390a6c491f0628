"""Stage 0: the EMA momentum schedule, the saved encoder copies, the loss terms and the logged
collapse metrics, each recomputed from the saved weights."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch


def test_ema_momentum_is_cosine_annealed_from_0_99_to_0_999():
    """The EMA momentum rises 0.99 -> 0.999 on a cosine, in every preset."""
    from training.config import Stage0Config, preset
    from training.stage0 import ema_decay_at

    for cfg in (Stage0Config(), preset("paper", "stage0"), preset("smoke", "stage0")):
        assert (cfg.ema_start, cfg.ema_end) == (0.99, 0.999)
        assert ema_decay_at(cfg, 0, 100) == pytest.approx(0.99)
        assert ema_decay_at(cfg, 50, 100) == pytest.approx(0.9945)
        assert ema_decay_at(cfg, 100, 100) == pytest.approx(0.999)
        assert ema_decay_at(cfg, 25, 100) == pytest.approx(0.999 - 0.009 * 0.5 * (1 + math.cos(math.pi / 4)))
        values = [ema_decay_at(cfg, s, 100) for s in range(101)]
        assert all(a <= b for a, b in zip(values, values[1:]))


def test_stage0_checkpoint_holds_the_ema_target_and_the_online_encoder(smoke_stage0):
    """stage0.pt holds the EMA target (which moved, and is not the online encoder) and the online
    encoder, exactly as trained."""
    from agents import AgentConfig
    from training.checkpointing import load_checkpoint
    from training.stage0 import Stage0Model

    cfg, _, result = smoke_stage0
    saved = load_checkpoint(result.checkpoint, "stage0")["state"]
    model_state = load_checkpoint(result.run_dir / "stage0_last.pt", "stage0-epoch")["state"]["model"]
    initial = Stage0Model(AgentConfig(horizons=tuple(cfg.horizons)), cfg.seed).target_encoder.state_dict()
    moved_from_init = moved_from_online = False
    for name, value in saved["target_encoder"].items():
        assert torch.equal(value, model_state[f"target_encoder.{name}"]), name
        assert torch.equal(saved["context_encoder"][name], model_state[f"agent.encoder.{name}"]), name
        if value.is_floating_point():
            moved_from_init |= not torch.equal(value, initial[name])
            moved_from_online |= not torch.equal(value, saved["context_encoder"][name])
    assert moved_from_init, "the EMA target never moved from its initial copy"
    assert moved_from_online, "the target encoder is the online encoder"


def test_stage0_loss_includes_the_weighted_covariance_term(smoke_stage0):
    """The optimised total includes the weighted VICReg variance and covariance terms."""
    from agents import AgentConfig
    from training.stage0 import Stage0Model, batch_losses, covariance_penalty
    from training.windows import build_window_set, split_episodes

    cfg, dataset, _ = smoke_stage0
    windows = build_window_set(split_episodes(dataset.split("train"), 2), lambda ep, obs: {"obs": obs},
                               cfg.context, cfg.horizons)
    n, group = next(iter(windows.groups.items()))
    model = Stage0Model(AgentConfig(horizons=tuple(cfg.horizons)), cfg.seed)
    with torch.no_grad():
        losses = batch_losses(model, windows, n, np.arange(min(16, group.n_windows)), cfg)
    assert cfg.covariance_weight == 0.04 and cfg.variance_weight == 1.0
    assert float(losses["covariance"]) > 0
    expected = losses["mean_target"] + cfg.variance_weight * losses["variance"] + cfg.covariance_weight * losses["covariance"]
    assert float(losses["total"]) == pytest.approx(float(expected), rel=1e-6)
    # covariance_penalty by hand: sum of squared off-diagonal covariances / D
    emb = torch.tensor([[1.0, 0.0], [0.0, 1.0], [2.0, 2.0]])  # cov(x, y) = 0.5 (sample, M - 1)
    assert float(covariance_penalty(emb)) == pytest.approx(2 * 0.5 ** 2 / 2)


def test_logged_collapse_metrics_are_those_of_the_saved_encoders(smoke_stage0):
    """online_* must be measured on the online (context) encoder, target_* on the EMA target,
    both recomputed from the saved weights."""
    from agents import AgentConfig
    from training.collapse import collapse_metrics
    from training.stage0 import Stage0Model
    from training.windows import build_window_set, split_episodes

    cfg, dataset, result = smoke_stage0
    record = [json.loads(line) for line in (result.run_dir / "stage0_log.jsonl").read_text().splitlines()][-1]
    from training.checkpointing import load_checkpoint
    saved = load_checkpoint(result.checkpoint, "stage0")["state"]
    model = Stage0Model(AgentConfig(horizons=tuple(cfg.horizons)), cfg.seed)
    model.agent.encoder.load_state_dict(saved["context_encoder"])
    model.target_encoder.load_state_dict(saved["target_encoder"])
    select = build_window_set(split_episodes(dataset.split("model_selection"), cfg.max_selection_episodes),
                              lambda ep, obs: {"obs": obs}, cfg.context, cfg.horizons)
    obs = torch.cat([select.groups[n].arrays["obs"][select.groups[n].arrays["active"]]
                     for n in sorted(select.groups)])[:20_000]  # active robot-frames of model_selection
    with torch.no_grad():
        online, target = collapse_metrics(model.agent.encode(obs)), collapse_metrics(model.target_encoder(obs))
    assert online["std_mean"] != pytest.approx(target["std_mean"], rel=1e-6)  # the two differ after training
    assert record["online_std"] == pytest.approx(online["std_mean"], rel=1e-6)
    assert record["online_effective_rank"] == pytest.approx(online["effective_rank"], rel=1e-6)
    assert record["target_std"] == pytest.approx(target["std_mean"], rel=1e-6)
    assert record["target_effective_rank"] == pytest.approx(target["effective_rank"], rel=1e-6)

