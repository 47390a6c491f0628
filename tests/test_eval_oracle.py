"""``swarm-eval oracle``: probes on the true targets read what is there, the label statistics and
persistence are right at their edges, and the command runs end to end or refuses in one line."""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from training import cli_eval
from training.eval.oracle import row_errors
from training.eval.oracle_config import OracleConfig
from training.eval.oracle_data import OracleTable, load_target_encoder, oracle_windows
from training.eval.oracle_stats import label_statistics, persistence_errors
from training.eval.pipeline import EvalConfig
from training.tokenizer import raw_field
from training.windows import episode_observations

T, N, Q = 200, 5, 10  # 91 windows at stride 2: more than the raw field's 119 features at budget 2
SCALES = np.ones(Q)


@dataclass
class _Episode:
    positions: np.ndarray  # [T, N, 2]
    velocities: np.ndarray  # [T, N, 2]
    task_vectors: np.ndarray  # [T, N, 2]
    active: np.ndarray  # [T, N]
    adjacency: np.ndarray  # [T, N, N]
    labels: np.ndarray  # [T, Q]
    meta: SimpleNamespace


class _Split:
    def __init__(self, episodes):
        self._episodes = episodes
        self.episodes = [e.meta for e in episodes]

    def load(self, i):
        return self._episodes[i]


class _Dataset:
    def __init__(self, splits):
        self._splits = {name: _Split(eps) for name, eps in splits.items()}

    def split(self, name):
        return self._splits[name]


def _episode(rng, index, task, labels_of):
    """An episode of random motion whose labels are ``labels_of(episode)`` ``[T, Q]``."""
    ep = _Episode(positions=rng.uniform(0, 1, (T, N, 2)).astype(np.float32),
                  velocities=rng.normal(0, 0.1, (T, N, 2)).astype(np.float32),
                  task_vectors=np.zeros((T, N, 2), np.float32), active=rng.uniform(size=(T, N)) < 0.8,
                  adjacency=np.zeros((T, N, N), bool), labels=np.zeros((T, Q), np.float32),
                  meta=SimpleNamespace(index=index, task=task, n_robots=N))
    ep.active[:, 0] = True  # every window has an active robot
    ep.labels = labels_of(ep).astype(np.float32)
    return ep


def _table(labels_of, seed=0):
    rng = np.random.default_rng(seed)
    splits = {name: [_episode(rng, i, ("flocking", "coverage")[i % 2], labels_of) for i in range(count)]
              for name, count in (("train", 6), ("model_selection", 2), ("id_test", 4))}
    load = functools.partial(oracle_windows, stride=2, scales=SCALES, change_tolerance=1e-6, short_horizon=2)
    return OracleTable(_Dataset(splits), load)


CFG = OracleConfig(eval=EvalConfig(budgets=(2, 4), n_draws=2, cv_folds=2), families=("model_selection", "id_test"),
                   ridge_alpha_grid=(1e-6, 1e-3, 1.0), c1b_budgets=(4,))


def _linear_in_raw_field(ep):
    """Labels that are a fixed linear function of the true raw field of the same frame."""
    obs = torch.from_numpy(episode_observations(ep))  # [T, N, 10]
    field = raw_field(obs[..., 0:6], obs[..., 0:2], torch.from_numpy(ep.active)).reshape(T, -1).double().numpy()
    mix = np.random.default_rng(7).normal(size=(field.shape[1], Q))  # [119, Q]
    return field @ mix + 3.0


def test_a_quantity_linear_in_the_oracle_features_is_read_exactly():
    table = _table(_linear_in_raw_field)
    paper, cv = CFG.probe_config(False), CFG.probe_config(True)
    const, _ = row_errors("constant", table, paper, cv, SCALES, progress=False)
    for row in ("paper_R", "cv_R"):
        errors, _ = row_errors(row, table, paper, cv, SCALES, progress=False)
        for family in CFG.families:
            assert errors[family].shape == (2, Q)
            assert errors[family][-1].max() < 1e-3 * const[family][-1].min(), (row, family)


def test_a_constant_label_has_no_within_episode_share_and_persistence_is_exact_on_it():
    def labels_of(ep):
        y = np.cumsum(np.random.default_rng(int(ep.positions[0, 0, 0] * 1e6)).normal(size=(T, Q)), axis=0)
        y[:, 0] = 5.0  # constant everywhere
        y[:, 1] = ep.positions[0, 0, 0]  # constant within each episode, varies between them
        return y

    table = _table(labels_of)
    stats = label_statistics(table, "id_test", eigen_floor=1e-6)
    share = np.asarray(stats["within_episode_share"])
    assert np.isfinite(share).all() and share[0] == 0.0 and share[1] < 1e-9 and share[2:].min() > 0.0
    assert stats["change_fraction"][0] == 0.0 and stats["change_fraction"][1] == 0.0
    assert stats["change_fraction"][2] == 1.0
    for short in (False, True):
        errors = persistence_errors(table, "id_test", SCALES, short)  # [1, Q]
        assert errors[0, 0] == 0.0 and errors[0, 1] == 0.0 and errors[0, 2:].min() > 0.0
    rank = stats["effective_rank"]["R"]
    assert rank["n_features"] == 119 and 1.0 <= rank["effective_rank"] <= 119


def test_the_true_latent_is_the_stage1_target_of_frame_t_plus_4(smoke_stage0):
    from training.stage1 import _episode_arrays

    _, dataset, result = smoke_stage0
    encoder = load_target_encoder(result.checkpoint)
    episode = dataset.split("id_test").load(0)
    win = oracle_windows(episode, 1, SCALES, 1e-6, 2, target_encoder=encoder)
    target = _episode_arrays(encoder, encoder, "cs-jepa")(episode, episode_observations(episode))["target"]
    ends = np.arange(15, episode.labels.shape[0] - 4)  # windows t = 15 .. T-5, stride 1
    assert win.features["Z"].shape == (len(ends), 17 * 65)
    np.testing.assert_allclose(win.features["Z"], target[ends + 4].reshape(len(ends), -1), rtol=1e-5, atol=1e-6)


def test_the_oracle_runs_end_to_end_on_the_smoke_dataset(smoke_data_dir, smoke_stage0, tmp_path, capsys):
    _, _, result = smoke_stage0
    out = tmp_path / "oracle"
    code = cli_eval.main(["oracle", "--data", str(smoke_data_dir), "--stage0", str(result.checkpoint),
                          "--out", str(out), "--preset", "smoke", "--families", "model_selection", "id_test",
                          "--rows", "persistence_t2", "persistence_t4", "paper_R", "paper_Z", "paper_y_t", "cv_R",
                          "-q"])
    assert code == 0
    assert {p.name for p in out.iterdir()} >= {"oracle.json", "oracle.md", "oracle.png", "oracle_config.json"}
    report = json.loads((out / "oracle.json").read_text())
    assert report["rows"] == ["constant", "persistence_t2", "persistence_t4", "paper_R", "paper_Z", "paper_y_t", "cv_R"]
    assert report["groups"] == ["model_selection", "id_test", "equal_weighted"]
    assert set(report["criteria"]["id_test"]) == {"C1_R", "C1_Z", "C1b_R", "C1b_Z", "C2", "C3"}
    assert report["criteria"]["id_test"]["C1_Z"] is None  # cv_Z was not asked for
    assert report["stage0"]["sha256"] and len(report["dataset"]["manifest_sha256"]) == 64
    for view in ("fixed", "unit", "label_variance"):
        assert report["scores"]["paper_Z"]["id_test"][view]["auc"] >= 0
    assert "C1b_R" in (out / "oracle.md").read_text()
    assert json.loads((out / "oracle_config.json").read_text())["families"] == ["model_selection", "id_test"]
    assert "id_test: C1_R" in capsys.readouterr().out


def _refusal(capsys, argv) -> str:
    code = cli_eval.main(["oracle", *argv])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_bad_input_is_one_line_and_exit_2(smoke_data_dir, smoke_stage0, tmp_path, capsys):
    _, _, result = smoke_stage0
    base = ["--data", str(smoke_data_dir), "--out", str(tmp_path / "o"), "--preset", "smoke"]
    assert "--rows" in _refusal(capsys, [*base, "--rows", "bogus"])
    assert "--bogus" in _refusal(capsys, [*base, "--bogus"])
    assert "unknown family" in _refusal(capsys, [*base, "--families", "nowhere"])
    assert "need --stage0" in _refusal(capsys, [*base, "--rows", "cv_Z"])
    assert "known key" in _refusal(capsys, [*base, "--set", "nonsense=1"])
    assert "train" in _refusal(capsys, [*base, "--families", "train"])
    assert "--stage0" in _refusal(capsys, [*base, "--stage0", str(result.run_dir / "stage0_config.json")])
    assert "dataset" in _refusal(capsys, ["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_the_config_is_strict_and_the_selection_split_is_scored_only_by_the_oracle():
    from training.eval.pipeline import EvalConfigError

    with pytest.raises(EvalConfigError, match="unknown"):
        OracleConfig.from_dict({"c9": 1})
    with pytest.raises(EvalConfigError, match="c1b_budgets"):
        replace(CFG, c1b_budgets=(24,))
    scoring = CFG.probe_config(True)
    assert scoring.families == ("model_selection", "id_test") and scoring.ridge_alpha_grid == CFG.ridge_alpha_grid
    assert replace(scoring, ridge_alpha_grid=()).families == scoring.families  # copies keep the exemption
    with pytest.raises(EvalConfigError, match="model_selection"):
        EvalConfig(families=("model_selection",))  # the method evaluation still refuses it
    assert OracleConfig.from_dict(CFG.to_dict()) == CFG
