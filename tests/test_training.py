"""Training config, windows, checkpoint files, selection, smoke training and predictions."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import torch

from agents import Agent, AgentConfig, unroll_window
from training.objectives import ObjectiveConfig
from training.predict import load_run_agent, predict_episode
from training.stage0 import Stage0Model
from training.stage0 import batch_losses as stage0_batch_losses
from training.stage1 import (
    Stage1Model,
    _episode_arrays,
    batch_losses,
    load_stage0,
    shared_state_sha256,
    train_stage1,
)
from training.tokenizer import tokenize
from training.windows import build_window_set, episode_observations, split_episodes
from training.checkpointing import (
    CheckpointError,
    atomic_save,
    capture_rng_state,
    check_resume_compatible,
    load_checkpoint,
    restore_rng_state,
)
from training.config import (
    ConfigError,
    Stage0Config,
    Stage1Config,
    config_from_dict,
    config_to_dict,
    preset,
)
from training.selection import SelectionState, evaluate_split_loss, select_epoch
from training.windows import SizeGroup, WindowSet, epoch_batches, row_normalised_adjacency, window_end_frames


# ----------------------------------------------------------------------------- config
def test_paper_stage1_preset_matches_the_paper_schedule():
    cfg = preset("paper", "stage1")
    assert (cfg.epochs, cfg.batch_size, cfg.lr, cfg.grad_clip) == (50, 256, 5e-4, 1.0)
    assert (cfg.weight_decay_start, cfg.weight_decay_end) == (1e-7, 1e-6)
    assert (cfg.context, cfg.horizons, cfg.anchor_weight, cfg.agreement_weight) == (16, (2, 4), 2.0, 0.0)
    assert cfg.weight_decay_at(0) == pytest.approx(1e-7)
    assert cfg.weight_decay_at(49) == pytest.approx(1e-6)
    assert cfg.weight_decay_at(0) < cfg.weight_decay_at(20) < cfg.weight_decay_at(30) < cfg.weight_decay_at(49)


def test_config_round_trips_and_rejects_unknown_keys_and_bad_types():
    for stage in ("stage0", "stage1"):
        for name in ("paper", "smoke"):
            cfg = preset(name, stage)
            assert config_from_dict(config_to_dict(cfg)) == cfg
    with pytest.raises(ConfigError, match="unknown stage1 config key"):
        Stage1Config.from_dict({"epochs": 3, "epoch": 3})
    with pytest.raises(ConfigError, match="must be int"):
        Stage1Config.from_dict({"epochs": "3"})
    with pytest.raises(ConfigError, match="method"):
        Stage1Config.from_dict({"method": "byol"})
    with pytest.raises(ConfigError, match="agreement_weight"):
        Stage1Config.from_dict({"agreement_weight": 0.5})
    with pytest.raises(ConfigError):
        Stage0Config.from_dict({"ema_start": 1.5})
    assert Stage1Config.from_dict({"lr": 1}).lr == 1.0  # an int is a valid float


def test_cli_style_overrides_parse_by_field_type():
    cfg = preset("paper", "stage1").with_overrides(["epochs=3", "lr=1e-3", "horizons=2,4", "method=future-recon"])
    assert (cfg.epochs, cfg.lr, cfg.horizons, cfg.method) == (3, 1e-3, (2, 4), "future-recon")
    for bad in (["epochz=3"], ["epochs"], ["epochs=three"], ["batch_size=0"]):
        with pytest.raises(ConfigError):
            preset("paper", "stage1").with_overrides(bad)
    with pytest.raises(ConfigError, match="unknown preset"):
        preset("tiny", "stage1")


# ----------------------------------------------------------------------------- windows
def test_window_end_frames_match_the_contract():
    ends = window_end_frames(200, context=16, max_horizon=4)
    assert len(ends) == 181 and ends[0] == 15 and ends[-1] == 195
    assert len(window_end_frames(40)) == 21
    assert len(window_end_frames(19)) == 0


def test_epoch_batches_cover_every_window_once_with_size_homogeneous_batches():
    sizes = {10: 181 * 3, 18: 181 * 2}
    batches = epoch_batches(sizes, batch_size=256, seed=7, epoch=0)
    for n in sizes:
        ids = np.concatenate([ids for m, ids in batches if m == n])
        assert np.array_equal(np.sort(ids), np.arange(sizes[n]))  # every window, exactly once
    assert all(len(ids) <= 256 for _, ids in batches)
    assert len(batches) == math.ceil(sizes[10] / 256) + math.ceil(sizes[18] / 256)
    again = epoch_batches(sizes, batch_size=256, seed=7, epoch=0)
    assert all(a[0] == b[0] and np.array_equal(a[1], b[1]) for a, b in zip(batches, again))
    other_epoch = epoch_batches(sizes, batch_size=256, seed=7, epoch=1)
    other_seed = epoch_batches(sizes, batch_size=256, seed=8, epoch=0)
    assert not np.array_equal(batches[0][1], other_epoch[0][1])
    assert not np.array_equal(batches[0][1], other_seed[0][1])


def test_size_group_gathers_context_and_future_slices():
    rng = np.random.default_rng(0)
    values = torch.from_numpy(rng.standard_normal((3, 40, 5, 4)).astype(np.float32))  # [E, T, N, D]
    ends = window_end_frames(40)
    group = SizeGroup(
        5, {"x": values}, np.repeat(np.arange(3), len(ends)), np.tile(ends, 3)
    )
    episode, end = np.array([0, 2, 1]), np.array([15, 20, 35])
    ctx = group.context("x", episode, end, 16)  # [3, 16, 5, 4]
    fut = group.future("x", episode, end, (2, 4))  # [3, 2, 5, 4]
    assert ctx.shape == (3, 16, 5, 4) and fut.shape == (3, 2, 5, 4)
    assert torch.equal(ctx[1], values[2, 5:21]) and torch.equal(fut[2, 1], values[1, 39])
    window_set = WindowSet({5: group}, 16, (2, 4))
    assert window_set.n_windows == 63
    ordered = window_set.ordered_batches(50)
    assert [len(ids) for _, ids in ordered] == [50, 13]


def test_row_normalised_adjacency_is_the_masked_mean():
    adj = np.array([[0, 1, 1], [1, 0, 0], [0, 0, 0]], dtype=bool)
    norm = row_normalised_adjacency(adj)
    assert np.allclose(norm, [[0, 0.5, 0.5], [1, 0, 0], [0, 0, 0]])


# ----------------------------------------------------------------------------- checkpoints
def test_atomic_save_round_trip_leaves_no_temp_files(tmp_path):
    path = tmp_path / "sub" / "last.pt"
    atomic_save({"kind": "stage1-epoch", "x": torch.arange(3)}, path)
    atomic_save({"kind": "stage1-epoch", "x": torch.arange(4)}, path)
    assert torch.equal(load_checkpoint(path, "stage1-epoch")["x"], torch.arange(4))
    assert sorted(os.listdir(path.parent)) == ["last.pt"]
    with pytest.raises(CheckpointError, match="not a stage0"):
        load_checkpoint(path, "stage0")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read"):
        load_checkpoint(tmp_path / "junk.pt", "stage0")
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt", "stage0")


def test_resume_compatibility_refuses_other_dataset_or_config():
    cfg = config_to_dict(preset("smoke", "stage1"))
    state = {"config": cfg, "dataset_manifest_sha256": "a" * 64}
    check_resume_compatible(state, cfg, "a" * 64, "last.pt")
    with pytest.raises(CheckpointError, match="dataset"):
        check_resume_compatible(state, cfg, "b" * 64, "last.pt")
    changed = dict(cfg, lr=1.0)
    with pytest.raises(CheckpointError, match="differs in: lr"):
        check_resume_compatible(state, changed, "a" * 64, "last.pt")


def test_rng_state_capture_restores_torch_and_numpy_streams():
    state = capture_rng_state()
    first = (torch.rand(3), np.random.rand(3))
    restore_rng_state(state)
    second = (torch.rand(3), np.random.rand(3))
    assert torch.equal(first[0], second[0]) and np.array_equal(first[1], second[1])


# ----------------------------------------------------------------------------- selection
def test_selection_picks_lowest_model_selection_loss_and_keeps_earliest_tie():
    records = [{"epoch": 0, "selection_loss": 3.0}, {"epoch": 1, "selection_loss": 1.0},
               {"epoch": 2, "selection_loss": 1.0}, {"epoch": 3, "selection_loss": float("nan")}]
    assert select_epoch(records) == 1
    state = SelectionState()
    assert state.update(0, 2.0) and not state.update(1, 2.0) and state.update(2, 1.5)
    assert SelectionState.from_dict(state.to_dict()) == state


def test_split_loss_is_window_weighted():
    batches = [(10, np.arange(3)), (18, np.arange(1))]
    losses = {10: 1.0, 18: 5.0}
    out = evaluate_split_loss(lambda n, ids: {"loss": torch.tensor(losses[n])}, batches)
    assert out["loss"] == pytest.approx((3 * 1.0 + 1 * 5.0) / 4)


# ----------------------------------------------------------------------------- smoke training
from conftest import SMOKE_TINY as TINY  # noqa: E402  (the shared smoke-run sizes)


@pytest.fixture(scope="module")
def smoke_runs(smoke_stage0, tmp_path_factory):
    """Smoke dataset, a short stage-0 run and one stage-1 run per method (shared by the tests)."""
    root = tmp_path_factory.mktemp("train")
    _, dataset, stage0 = smoke_stage0
    runs = {}
    for method in ("cs-jepa", "future-recon"):
        cfg = preset("smoke", "stage1").replace(method=method, seed=1, epochs=3, **TINY)
        runs[method] = (cfg, train_stage1(cfg, dataset, stage0.checkpoint, root / method, progress=False))
    return dataset, stage0, runs


def _selection_loss(model, dataset, stage0_state, cfg):
    target_encoder = Stage0Model(AgentConfig(), 0).target_encoder
    target_encoder.load_state_dict(stage0_state["state"]["target_encoder"])
    windows = build_window_set(split_episodes(dataset.split("model_selection"), cfg.max_selection_episodes),
                               _episode_arrays(model.agent.encoder, target_encoder, cfg.method), 16, (2, 4))
    return evaluate_split_loss(lambda n, ids: batch_losses(model, windows, n, ids, ObjectiveConfig()),
                               windows.ordered_batches(64))


def test_stage0_writes_both_encoder_copies_and_logs_collapse_metrics(smoke_runs):
    _, stage0, _ = smoke_runs
    ckpt = load_stage0(stage0.checkpoint)
    assert set(ckpt["state"]) == {"context_encoder", "target_encoder"}
    record = [json.loads(line) for line in (stage0.run_dir / "stage0_log.jsonl").read_text().splitlines()][0]
    for key in ("train_loss", "selection_loss", "online_std", "online_effective_rank", "target_effective_rank"):
        assert math.isfinite(record[key])
    assert record["online_effective_rank"] > 1.0  # not collapsed to a single direction


@pytest.mark.parametrize("method", ["cs-jepa", "future-recon"])
def test_smoke_training_reduces_the_self_supervised_loss(smoke_runs, method):
    dataset, stage0, runs = smoke_runs
    cfg, result = runs[method]
    ckpt = load_stage0(stage0.checkpoint)
    initial = Stage1Model(AgentConfig(), method, cfg.seed)
    initial.freeze_encoder(ckpt["state"]["context_encoder"])
    before = _selection_loss(initial, dataset, ckpt, cfg)
    assert result.best_loss < 0.8 * before["total"]  # the selected epoch clearly beats the initialisation
    log = [json.loads(line) for line in (result.run_dir / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [0, 1, 2]
    assert log[-1]["train_loss"] < log[0]["train_loss"]
    component = "L_CS" if method == "cs-jepa" else "L_FR"
    assert f"train_{component}" in log[0] and "train_L_anchor" in log[0] and "selection_L_anchor" in log[0]
    assert all(r["threads"] == torch.get_num_threads() for r in log)  # bitwise results depend on it
    # both terms are trained, not just their sum: each beats the initialisation on the selection split
    best = log[result.best_epoch]
    assert best[f"selection_{component}"] < 0.9 * before["target"], (best, before)
    assert best["selection_L_anchor"] < 0.9 * before["anchor"], (best, before)
    assert result.best_epoch == int(np.argmin([r["selection_loss"] for r in log]))
    # the logged selection loss is the paper objective (lambda = 2) of best.pt on model_selection
    best_ckpt = load_checkpoint(result.run_dir / "best.pt", "stage1")
    selected = Stage1Model(AgentConfig(), method, cfg.seed)
    selected.load_state_dict(best_ckpt["state"]["model"])
    selected.eval()
    with torch.no_grad():
        recomputed = _selection_loss(selected, dataset, ckpt, cfg)
    assert cfg.anchor_weight == ObjectiveConfig().anchor_weight == 2.0
    assert recomputed["total"] == pytest.approx(best_ckpt["selection_loss"], rel=1e-5)
    assert recomputed["total"] == pytest.approx(best["selection_loss"], rel=1e-5)
    deployed = load_run_agent(result.run_dir)
    assert deployed.deployed_parameter_count() == Agent(AgentConfig()).deployed_parameter_count()


def test_paired_methods_start_from_bitwise_identical_shared_state():
    cs, fr = Stage1Model(AgentConfig(), "cs-jepa", 5), Stage1Model(AgentConfig(), "future-recon", 5)
    for name, value in cs.state_dict().items():  # agent + anchor head; the raw decoder is FR-only
        assert torch.equal(value, fr.state_dict()[name]), name
    other = Stage1Model(AgentConfig(), "cs-jepa", 6)
    assert not torch.equal(cs.agent.memory.cell.weight_hh, other.agent.memory.cell.weight_hh)
    # window order depends on (seed, epoch) only: the batch plan has no method argument at all
    assert epoch_batches({6: 50, 8: 40}, 16, 5, 2)[0][1].tolist() == epoch_batches({6: 50, 8: 40}, 16, 5, 2)[0][1].tolist()


def test_precomputed_targets_match_the_tokenizer_over_the_target_encoder(smoke_runs):
    dataset, stage0, _ = smoke_runs
    ckpt = load_stage0(stage0.checkpoint)
    model = Stage1Model(AgentConfig(), "cs-jepa", 0)
    model.freeze_encoder(ckpt["state"]["context_encoder"])
    target_encoder = Stage0Model(AgentConfig(), 0).target_encoder
    target_encoder.load_state_dict(ckpt["state"]["target_encoder"])
    episode = dataset.split("train").load(0)
    windows = build_window_set([episode], _episode_arrays(model.agent.encoder, target_encoder, "cs-jepa"), 16, (2, 4))
    (group,) = windows.groups.values()
    obs = torch.from_numpy(episode_observations(episode))  # [T, N, 10]
    with torch.no_grad():
        z = tokenize(target_encoder(obs), obs[..., :2], torch.from_numpy(np.array(episode.active)))  # [T, 17, 65]
        assert torch.allclose(group.arrays["target"][0], z, atol=1e-6)
        assert torch.allclose(group.arrays["e"][0], model.agent.encoder(obs), atol=1e-6)
    assert group.n_windows == len(window_end_frames(episode.n_steps))


def test_predict_episode_matches_a_per_window_reference_unroll(smoke_runs):
    dataset, _, runs = smoke_runs
    agent = load_run_agent(runs["cs-jepa"][1].run_dir)
    for split in ("id_test", "size_ood"):
        episode = dataset.split(split).load(0)
        pred = predict_episode(agent, episode, stride=3)
        n, ends = episode.n_robots, window_end_frames(episode.n_steps)[::3]
        assert pred.z_hat.shape == (len(ends), n, 1105) and pred.h.shape == (len(ends), n, 64)
        assert pred.z_hat.dtype == np.float32 and pred.active.shape == (len(ends), n)
        assert np.array_equal(pred.t, ends) and np.array_equal(pred.labels, episode.labels[ends + 4])
        assert pred.n_robots == n and pred.task == episode.meta.task
        k = len(ends) // 2
        t = int(ends[k])
        obs = torch.from_numpy(episode_observations(episode))[None, t - 15 : t + 1]  # [1, 16, N, 10]
        adj = torch.from_numpy(np.array(episode.adjacency))[None, t - 15 : t + 1]  # [1, 16, N, N]
        with torch.no_grad():
            h = unroll_window(agent, obs, adj)  # [1, N, 64]
            z = agent.predict_collective(h)[0, :, 1].reshape(n, -1)  # [N, 1105]
        assert np.allclose(pred.z_hat[k], z.numpy(), atol=1e-5)
        assert np.allclose(pred.h[k], h[0].numpy(), atol=1e-6)


def test_paired_runs_of_one_seed_start_from_the_same_shared_state(smoke_runs):
    """What train_stage1 actually built (recorded in config.json), not just the constructor."""
    _, stage0, runs = smoke_runs
    shas = {m: json.loads((result.run_dir / "config.json").read_text())["initial_shared_state_sha256"]
            for m, (_, result) in runs.items()}
    assert shas["cs-jepa"] == shas["future-recon"]
    other = Stage1Model(AgentConfig(), "cs-jepa", 2)  # another seed, same frozen encoder
    other.freeze_encoder(load_stage0(stage0.checkpoint)["state"]["context_encoder"])
    assert shared_state_sha256(other) != shas["cs-jepa"]


def test_stage0_reduces_its_selection_loss(smoke_runs):
    dataset, stage0, _ = smoke_runs
    cfg = preset("smoke", "stage0").replace(epochs=1, **TINY)  # as in the fixture
    select = build_window_set(split_episodes(dataset.split("model_selection"), cfg.max_selection_episodes),
                              lambda episode, obs: {"obs": obs}, cfg.context, cfg.horizons)
    untrained = Stage0Model(AgentConfig(), cfg.seed)
    with torch.no_grad():
        before = evaluate_split_loss(lambda n, ids: stage0_batch_losses(untrained, select, n, ids, cfg),
                                     select.ordered_batches(64))
    log = [json.loads(line) for line in (stage0.run_dir / "stage0_log.jsonl").read_text().splitlines()]
    assert log[-1]["selection_loss"] < 0.95 * before["total"], (log[-1]["selection_loss"], before)  # 0.90 measured


def test_every_checkpoint_carries_the_resolved_config(smoke_runs):
    _, stage0, runs = smoke_runs
    stage0_cfg = preset("smoke", "stage0").replace(epochs=1, **TINY)
    assert load_checkpoint(stage0.checkpoint, "stage0")["config"] == config_to_dict(stage0_cfg)
    for method, (cfg, result) in runs.items():
        resolved = config_to_dict(cfg)
        assert load_checkpoint(result.run_dir / "best.pt", "stage1")["config"] == resolved
        assert json.loads((result.run_dir / "config.json").read_text())["config"] == resolved
        meta = Agent.load_meta(result.run_dir / "deploy.pt")
        assert meta["training_config"] == json.loads(json.dumps(resolved)), method  # tuples -> lists
        assert meta["method"] == method and meta["seed"] == cfg.seed


def test_a_training_batch_reads_no_frame_after_its_window_but_the_targets(smoke_runs):
    """Poison every frame a window must not see (context arrays after its last frame, the future
    embeddings and activity between the horizons): the losses stay bitwise the same."""
    dataset, stage0, runs = smoke_runs
    cfg, _ = runs["cs-jepa"]
    ckpt = load_stage0(stage0.checkpoint)
    model = Stage1Model(AgentConfig(), "cs-jepa", cfg.seed)
    model.freeze_encoder(ckpt["state"]["context_encoder"])
    target_encoder = Stage0Model(AgentConfig(), 0).target_encoder
    target_encoder.load_state_dict(ckpt["state"]["target_encoder"])
    windows = build_window_set(split_episodes(dataset.split("train"), cfg.max_train_episodes),
                               _episode_arrays(model.agent.encoder, target_encoder, "cs-jepa"), 16, (2, 4))
    n_robots, group = next(iter(windows.groups.items()))
    # one window per episode (the earliest), so poisoning one window's future spares the others
    first = {int(ep): i for i, ep in reversed(list(enumerate(group.window_episode)))}
    ids = np.array(sorted(first.values()))
    clean = batch_losses(model, windows, n_robots, ids, ObjectiveConfig())
    for i in ids:
        ep, end = int(group.window_episode[i]), int(group.window_end[i])
        group.arrays["adjacency"][ep, end + 1:] = float("nan")
        for name in ("e", "target"):
            for frame in range(end + 1, group.arrays[name].shape[1]):
                if frame - end not in (2, 4):
                    group.arrays[name][ep, frame] = float("nan")
        for frame in range(end + 1, group.arrays["active"].shape[1]):
            if frame - end not in (2, 4):
                group.arrays["active"][ep, frame] = ~group.arrays["active"][ep, frame]
    poisoned = batch_losses(model, windows, n_robots, ids, ObjectiveConfig())
    for name, value in clean.items():
        assert torch.equal(value, poisoned[name]), name
