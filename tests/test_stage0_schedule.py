"""Stage 0's schedule: the plateau stopping rule, the kept best epoch, resume with the patience
state, the paper-v1 preset and old configs, variance floor 0, the mass figures, ``describe CKPT``."""

from __future__ import annotations

import json

import pytest
import torch

from conftest import SMOKE_TINY


def test_the_plateau_rule_stops_at_the_right_epoch_and_keeps_the_lowest_loss():
    from training.plateau import plateau_state, stop_reason

    # 1.0 -> 0.9 improves (>= 0.5 %); 0.899 is the lowest loss but not a 0.5 % improvement of 0.9.
    losses = [1.0, 0.9, 0.899, 0.95, 0.9, 0.91]
    reasons = [stop_reason(losses[:k], 40, 4, 0.005) for k in range(1, len(losses) + 1)]
    assert reasons == [None, None, None, None, None, "plateau"]  # 4 stale epochs after epoch 1
    state = plateau_state(losses, 0.005)
    assert (state.best_epoch, state.best_loss, state.reference_loss, state.stale_epochs) == (2, 0.899, 0.9, 4)
    assert stop_reason(losses[:3], 3, 4, 0.005) == "max_epochs"
    assert stop_reason(losses, 40, 0, 0.005) is None  # patience 0: never early
    assert plateau_state([2.0, 1.0, 1.0], 0.0).best_epoch == 1  # ties keep the earlier epoch


def test_paper_v1_is_the_first_schedule_and_old_configs_load_as_it():
    from training.config import Stage0Config, config_from_dict, preset

    paper, v1 = preset("paper", "stage0"), preset("paper-v1", "stage0")
    assert (paper.epochs, paper.patience, paper.min_delta, paper.keep_epoch) == (40, 4, 0.005, "best")
    assert (v1.epochs, v1.patience, v1.keep_epoch) == (3, 0, "last")
    assert preset("paper-v1", "stage1") == preset("paper", "stage1")
    old = {k: v for k, v in v1.to_dict().items() if k not in ("patience", "min_delta", "keep_epoch")}
    assert Stage0Config.from_dict(old) == v1
    assert config_from_dict({"stage": "stage0", **old}) == v1
    assert Stage0Config.from_dict(paper.to_dict()) == paper  # a full record keeps its values


def _run(smoke_data_dir, out, **changes):
    from training.config import preset
    from training.data import open_dataset
    from training.stage0 import train_stage0

    cfg = preset("smoke", "stage0").replace(**{**SMOKE_TINY, **changes})
    return cfg, train_stage0(cfg, open_dataset(smoke_data_dir), out, progress=False)


def _run_killed_at(monkeypatch, at: tuple[int, int], data, out, **changes) -> None:
    """Start a stage-0 run that dies at (epoch, batch), as SWARM_TRAIN_KILL_AT=E:B does, without a process."""
    import training.checkpointing as checkpointing

    class Killed(Exception):
        pass

    def kill(kill_at, epoch, batch):
        if (epoch, batch) == at:
            raise Killed

    with monkeypatch.context() as patch:
        patch.setattr(checkpointing, "maybe_kill", kill)
        with pytest.raises(Killed):
            _run(data, out, **changes)

def _log(run) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k != "seconds"}
            for line in (run / "stage0_log.jsonl").read_text().splitlines()]


# A 50 % relative improvement is never reached: the run stops after epoch `patience`.
_PLATEAU = dict(epochs=8, patience=2, min_delta=0.5)


def test_a_killed_run_resumes_to_the_uninterrupted_result(smoke_data_dir, tmp_path, monkeypatch):
    """Killed inside the epoch that ends the plateau, the rerun restores the patience state from
    its log, trains that epoch, stops there and keeps the same best epoch, bitwise."""
    _, straight = _run(smoke_data_dir, tmp_path / "straight", **_PLATEAU)
    records = _log(straight.run_dir)
    assert len(records) == 3 and straight.epochs_run == 3
    saved = torch.load(straight.checkpoint, weights_only=False)
    best = min(range(3), key=lambda e: records[e]["selection_loss"])
    assert saved["stopping"] == {"reason": "plateau", "epochs_run": 3, "max_epochs": 8, "kept_epoch": best,
                                 "keep_epoch": "best", "best_epoch": best}
    assert saved["epoch"] == best and saved["criteria"]["selection_loss"] == records[best]["selection_loss"]

    _run_killed_at(monkeypatch, (2, 1), smoke_data_dir, tmp_path / "killed", **_PLATEAU)
    assert not (tmp_path / "killed" / "stage0.pt").exists() and len(_log(tmp_path / "killed")) == 2
    _, resumed = _run(smoke_data_dir, tmp_path / "killed", **_PLATEAU)
    assert resumed.epochs_run == 1 and _log(resumed.run_dir) == records
    again = torch.load(resumed.checkpoint, weights_only=False)
    assert again["stopping"] == saved["stopping"]
    for part in ("context_encoder", "target_encoder"):
        assert all(torch.equal(again["state"][part][k], v) for k, v in saved["state"][part].items()), part
    _, finished = _run(smoke_data_dir, tmp_path / "killed", **_PLATEAU)
    assert finished.epochs_run == 0 and "already finished (3 epochs)" in finished.summary


def test_the_ema_schedule_spans_the_cap_not_the_epochs_run():
    from training.config import Stage0Config
    from training.stage0 import ema_decay_at

    cfg = Stage0Config(epochs=40)
    assert ema_decay_at(cfg, 10 * 85, 40 * 85) == pytest.approx(
        cfg.ema_end - (cfg.ema_end - cfg.ema_start) * 0.5 * (1 + 0.5 ** 0.5))


def test_variance_floor_0_turns_the_hinge_off_and_trains(smoke_data_dir, tmp_path):
    from training.collapse import variance_hinge

    emb = torch.randn(50, 8, requires_grad=True)
    hinge = variance_hinge(emb, floor=0.0)
    hinge.backward()
    assert float(hinge.detach()) == 0.0 and torch.count_nonzero(emb.grad) == 0
    _, result = _run(smoke_data_dir, tmp_path / "floor0", epochs=1, variance_floor=0.0)
    (record,) = _log(result.run_dir)
    assert record["train_variance_hinge"] == 0.0 and record["selection_variance_hinge"] == 0.0
    assert all(record[k] > 0 for k in ("train_loss", "target_std", "target_effective_rank"))


def test_mass_figures_recover_a_linear_mass_and_not_noise():
    from training.mass_probe import mass_figures

    gen = torch.Generator().manual_seed(0)
    z = torch.randn(3000, 17, 65, generator=gen, dtype=torch.float64)  # more frames than features
    z[..., 64] = 0.01 * z[..., :3].sum(dim=-1)  # the mass: a linear read of the features, small
    z[:, 0, 64] = 1.0  # the global token's mass is constant
    figures = mass_figures(z[:1500], z[1500:], alpha=1e-3)
    assert figures["mass_recovery_r2"] == pytest.approx(1.0, abs=1e-4)
    assert figures["mass_variance_share"] < 1e-3
    assert figures["mass_variance_share_standardised"] == pytest.approx(16 / (17 * 65 - 1))
    noise = mass_figures(z[:1500], torch.randn(1500, 17, 65, generator=gen, dtype=torch.float64))
    assert noise["mass_recovery_r2"] < 0.1


def test_describe_names_a_stage0_checkpoint_and_its_figures(smoke_data_dir, tmp_path, capsys):
    from training.cli_train import main

    _, result = _run(smoke_data_dir, tmp_path / "run", **_PLATEAU)
    assert main(["describe", str(result.checkpoint)]) == 0
    out = capsys.readouterr().out
    for needle in ("a stage-0 checkpoint", "stop after 2 without a 0.5 relative improvement", "plateau after 3",
                   "kept epoch", "selection loss", "effective rank", "mass recovery R^2", "variance floor 1"):
        assert needle in out, (needle, out)
    assert main(["describe", str(result.run_dir / "stage0_last.pt")]) == 0
    assert "stage-0 resume checkpoint" in capsys.readouterr().out
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    for path in (bad, tmp_path / "missing.pt"):
        assert main(["describe", str(path)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("swarm-train: error:"), err


def test_the_committed_stage0_is_the_paper_v1_schedule(capsys):
    """results/replication/stage0 predates the plateau schedule: its config loads as paper-v1 and
    describe reads it as a fixed 3-epoch run with its logged figures."""
    from pathlib import Path

    from training.cli_train import main
    from training.config import config_from_dict, preset

    run = Path(__file__).resolve().parents[1] / "results" / "replication" / "stage0"
    recorded = json.loads((run / "stage0_config.json").read_text())["config"]
    assert config_from_dict(recorded) == preset("paper-v1", "stage0")
    assert main(["describe", str(run / "stage0.pt")]) == 0
    out = capsys.readouterr().out
    assert "3 epochs, no early stop, last epoch kept" in out and "kept epoch 2" in out
    assert "selection loss 0.59962" in out and "mass recovery R^2 not recorded" in out


def test_a_resume_file_from_before_the_schedule_fields_resumes_as_paper_v1(smoke_data_dir, tmp_path, monkeypatch):
    from training.config import Stage0Config

    v1 = dict(epochs=2, patience=0, keep_epoch="last")

    _run_killed_at(monkeypatch, (1, 1), smoke_data_dir, tmp_path / "old", **v1)
    resume_path = tmp_path / "old" / "stage0_last.pt"
    resume = torch.load(resume_path, weights_only=False)
    assert "selection" not in resume  # keep_epoch "last" keeps no selection state, as before
    for name in Stage0Config.later_fields:
        del resume["config"][name]
    torch.save(resume, resume_path)
    _, resumed = _run(smoke_data_dir, tmp_path / "old", **v1)
    assert resumed.epochs_run == 1 and torch.load(resumed.checkpoint, weights_only=False)["epoch"] == 1
    assert not (tmp_path / "old" / "stage0_best.pt").exists()
