"""Robustness of ``swarm-eval``, ``swarm-experiment label-efficiency`` and ``swarm-data``: edited
datasets, mislabelled runs, bad config values, damaged caches, an unusable ``--out``, reruns with
other settings, step timings that survive a kill, and the label-variance statistic's frames.

A smoke dataset (~1 s) and two randomly initialised agents stand in for trained runs; they are
scored once per module with one evaluation family (a few seconds)."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from training import cli_data, cli_eval, cli_experiment
from training.eval import evaluate_runs
from training.data.config import ConfigError, DataConfig
from training.eval.pipeline import EvalConfig, EvalConfigError

FAST = ["--preset", "smoke", "--no-progress", "--set", "families=id_test"]
PAIR = ("cs-jepa-seed0", "future-recon-seed0")


def _one_line_refusal(capsys, code: int) -> str:
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    """``(data, runs, scored eval folder)``: smoke data, a stand-in pair of runs, their cache."""
    from agents import Agent
    from training.data import open_dataset

    root = tmp_path_factory.mktemp("cohort")
    data = root / "data"
    assert cli_data.main(["--preset", "smoke", "--out", str(data), "--no-progress"]) == 0
    manifest_sha = open_dataset(data).manifest_sha256
    runs = root / "runs"
    for name in PAIR:
        method, seed = name.rsplit("-seed", 1)
        run = runs / name
        run.mkdir(parents=True)
        Agent(seed=int(seed)).export(run / "deploy.pt", {"method": method, "seed": int(seed)})
        (run / "config.json").write_text(json.dumps({"config": {"method": method, "seed": int(seed)},
                                                     "dataset_manifest_sha256": manifest_sha,
                                                     "stage0_sha256": "a" * 64}))
    scored = root / "eval"
    assert cli_eval.main(["--data", str(data), "--runs", *(str(runs / n) for n in PAIR), "--out", str(scored),
                          *FAST]) == 0
    return data, runs, scored


def _eval(data, runs, out, *extra, run_dirs=None):
    run_dirs = run_dirs or [str(runs / n) for n in PAIR]
    return cli_eval.main(["--data", str(data), "--runs", *run_dirs, "--out", str(out), *FAST, *extra])


# Defect 1: the dataset files are checked against the manifest's sha256 before scoring.
def test_an_edited_dataset_file_is_refused_naming_the_file(cohort, tmp_path, capsys):
    data, runs, _ = cohort
    edited = tmp_path / "data"
    shutil.copytree(data, edited)
    target = sorted(edited.glob("id_test/*/positions.npy"))[0]
    raw = bytearray(target.read_bytes())
    raw[-1] ^= 1  # same size, so only the hash can tell
    target.write_bytes(bytes(raw))
    err = _one_line_refusal(capsys, _eval(edited, runs, tmp_path / "out"))
    assert "positions.npy" in err and "sha256 mismatch" in err
    assert not (tmp_path / "out" / "results.json").exists()


# Defect 2: ROOT/experiment.json records the settings; a rerun with others is refused.
def _stub_steps(monkeypatch, calls, fail_at=None):
    """Replace the driven CLIs by stand-ins that write just the artefacts the runner checks for."""
    from training import cli_train
    from training.data.config import preset as data_preset

    def data_main(argv):
        calls.append("dataset")
        out, seed = Path(argv[argv.index("--out") + 1]), int(argv[argv.index("--seed") + 1])
        out.mkdir(parents=True, exist_ok=True)
        config = {**data_preset(argv[argv.index("--preset") + 1]).to_dict(), "seed": seed}
        (out / "manifest.json").write_text(json.dumps({"config": config}))
        return 0

    def train_main(argv):
        name = f"{argv[0]} {argv[argv.index('--method') + 1] if '--method' in argv else ''}".strip()
        calls.append(name)
        if fail_at == name:
            raise KeyboardInterrupt  # as if the runner were killed during this step
        out = Path(argv[argv.index("--out") + 1])
        out.mkdir(parents=True, exist_ok=True)
        if argv[0] == "stage0":
            (out / "stage0.pt").write_bytes(b"stage0")
        else:
            (out / "deploy.pt").write_bytes(b"deploy")
            (out / "config.json").write_text("{}")
        return 0

    def eval_main(argv):
        calls.append("evaluation")
        return 0

    monkeypatch.setattr(cli_data, "main", data_main)
    monkeypatch.setattr(cli_train, "main", train_main)
    monkeypatch.setattr(cli_eval, "main", eval_main)


def test_experiment_rerun_with_other_settings_is_refused_and_timings_survive_a_kill(tmp_path, monkeypatch,
                                                                                   capsys):
    root = tmp_path / "exp1"
    base = ["label-efficiency", "--seeds", "1", "--preset", "smoke", "--out", str(root), "--no-progress"]
    calls: list[str] = []
    _stub_steps(monkeypatch, calls, fail_at="stage1 future-recon")
    assert cli_experiment.main(base) == 130  # killed during the second stage-1 run
    rows = [json.loads(line) for line in (root / "timings.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == ["dataset", "stage 0", "stage 1 cs-jepa seed 0"]
    settings = json.loads((root / "experiment.json").read_text())
    assert settings == {"experiment": "label-efficiency", "preset": "smoke", "data_seed": 0, "stage0_seed": 0,
                        "stage0_overrides": {}, "stage1_overrides": {}, "seeds": [0]}

    calls.clear()
    _stub_steps(monkeypatch, calls)
    capsys.readouterr()
    err = _one_line_refusal(capsys, cli_experiment.main([*base, "--data-seed", "7", "--stage0-seed", "3"]))
    assert "--data-seed 0 --stage0-seed 0" in err and "--data-seed 7" in err and calls == []
    err = _one_line_refusal(capsys, cli_experiment.main([*base[:4], "paper", *base[5:], "--seeds", "2"]))
    assert "--preset smoke" in err and calls == []
    # More seeds and another --jobs are the same experiment: resumed, seeds recorded.
    assert cli_experiment.main([*base, "--seeds", "2", "--jobs", "1"]) == 0
    assert calls == ["stage1 future-recon", "stage1 cs-jepa", "stage1 future-recon", "evaluation"]
    assert json.loads((root / "experiment.json").read_text())["seeds"] == [0, 1]
    # A root made before experiment.json existed is checked against what its artefacts record.
    (root / "experiment.json").unlink()
    capsys.readouterr()
    err = _one_line_refusal(capsys, cli_experiment.main([*base, "--data-seed", "5"]))
    assert "data" in err and "--data-seed 0" in err
    assert not (root / "experiment.json").exists()


# Defect 3: seeds name their key and refuse before any work; a damaged cache is recomputed;
# an --out that is a file is refused up front.
def test_bad_seeds_damaged_cache_and_out_file(cohort, tmp_path, capsys):
    data, runs, scored = cohort
    out = tmp_path / "out"
    shutil.copytree(scored / "cache", out / "cache")  # statistics settings do not invalidate it
    for key in ("stats_seed", "draw_seed", "fourier_seed"):
        capsys.readouterr()
        err = _one_line_refusal(capsys, _eval(data, runs, out, "--set", f"{key}=-1"))
        assert f"{key} must be a non-negative integer" in err
    assert not (out / "results.json").exists()

    good = (out / "cache" / f"{PAIR[0]}.npz").read_bytes()
    (out / "cache" / f"{PAIR[0]}.npz").write_bytes(good[:300])  # truncated: zipfile.BadZipFile
    (out / "cache" / f"{PAIR[1]}.npz").write_bytes(b"x\n")
    capsys.readouterr()
    assert _eval(data, runs, out) == 0
    notes = [line for line in capsys.readouterr().err.splitlines() if "damaged" in line]
    assert len(notes) == 2 and all("recomputing" in line for line in notes), notes
    results = json.loads((out / "results.json").read_text())
    assert not any(meta["from_cache"] for meta in results["runs"].values())
    reference = json.loads((scored / "results.json").read_text())
    assert results["per_run"] == reference["per_run"]  # recomputed, the same scores

    a_file = tmp_path / "a-file"
    a_file.write_text("keep me")
    for target in (a_file, a_file / "below"):
        capsys.readouterr()
        assert "not a folder" in _one_line_refusal(capsys, _eval(data, runs, target, "--no-cache"))
    assert a_file.read_text() == "keep me"


@pytest.mark.parametrize("name", ["results.json", "table.md", "seed_effects.png"])
def test_a_folder_where_a_report_goes_is_refused_before_the_scoring(cohort, tmp_path, capsys, name):
    # It failed with a traceback after all the scoring, and with table.md in the way the new
    # results.json had already replaced the old one (a mix of two evaluations).
    data, runs, scored = cohort
    out = tmp_path / "out"
    shutil.copytree(scored, out)
    (out / name).unlink()
    (out / name).mkdir()
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    capsys.readouterr()
    assert f"{out / name} exists and is not a file" in _one_line_refusal(capsys, _eval(data, runs, out))
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_a_report_write_that_fails_leaves_the_previous_evaluation_whole(cohort, tmp_path, capsys, monkeypatch):
    # A full disk after results.json was replaced left a new results.json next to old reports.
    from training.eval import reports

    data, runs, scored = cohort
    out = tmp_path / "out"
    shutil.copytree(scored, out)
    (out / "results.json").write_text('{"previous": true}')
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    real_plot = reports.plot_auc_reduction

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(reports, "plot_auc_reduction", full_disk)  # table.md and one figure are written first
    with pytest.raises(OSError):
        cli_eval.run(["--data", str(data), "--runs", *(str(runs / n) for n in PAIR), "--out", str(out), *FAST])
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert not (out / evaluate_runs.STAGING_DIR).exists()
    monkeypatch.setattr(reports, "plot_auc_reduction", real_plot)
    assert _eval(data, runs, out) == 0  # the next run publishes everything
    assert json.loads((out / "results.json").read_text()) != {"previous": True}
    assert not (out / evaluate_runs.STAGING_DIR).exists()


# Defect 4: non-finite or out-of-range numbers are refused when the config is built.
@pytest.mark.parametrize("field, value", [("ridge_alpha", float("nan")), ("ridge_alpha", float("inf")),
                                          ("confidence", float("nan")), ("auc_weights", (float("nan"), 0.5, 0.5)),
                                          ("auc_weights", (-0.5, 1.0, 0.5)), ("n_draws", 2.5)])
def test_non_finite_or_out_of_range_config_values_are_refused(field, value):
    with pytest.raises(EvalConfigError, match=field):
        EvalConfig(**{field: value})


def test_ridge_alpha_nan_is_refused_by_the_cli_before_any_work(cohort, tmp_path, capsys):
    data, runs, _ = cohort
    for raw in ("nan", "inf", "1e400"):
        capsys.readouterr()
        assert "ridge_alpha" in _one_line_refusal(capsys, _eval(data, runs, tmp_path / "o", "--set",
                                                                f"ridge_alpha={raw}"))
    assert not (tmp_path / "o").exists()


def test_paper_budgets_on_a_smoke_dataset_are_refused_with_a_hint(cohort, tmp_path, capsys):
    data, runs, _ = cohort
    code = cli_eval.main(["--data", str(data), "--runs", *(str(runs / n) for n in PAIR), "--out", str(tmp_path / "o"),
                          "--no-progress"])
    err = _one_line_refusal(capsys, code)
    assert err.endswith("label budget 24 exceeds the label pool of 12 episodes (a smoke dataset: pass --preset "
                        "smoke, whose label budgets are 2,4,8)"), err
    assert not (tmp_path / "o").exists()


def test_the_headline_is_printed_on_stdout_and_quiet_hides_the_progress(cohort, tmp_path, capsys):
    data, runs, scored = cohort
    out = tmp_path / "out"
    shutil.copytree(scored / "cache", out / "cache")
    capsys.readouterr()
    assert cli_eval.main(["--data", str(data), "--runs", *(str(runs / n) for n in PAIR), "--out", str(out),
                          "--preset", "smoke", "--set", "families=id_test", "-q"]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""
    lines = captured.out.splitlines()
    assert lines[0].startswith("Future-Recon minus CS-JEPA error AUC, equal-weighted over the evaluation "
                               "families, 1 paired seed(s), 95% CI, sign-flip p; positive favours CS-JEPA")
    effects = json.loads((out / "results.json").read_text())["effects"]
    z = effects["z"]["acc"]["equal_weighted"]["auc"]["mean"]
    assert len(lines) == 1 + len(effects) <= 15 and lines[1].startswith("  Z_hat(t+4) probe ")
    assert f"accuracy {z:+.6f} [" in lines[1] and "; agreement " in lines[1]


# Defect 5: method and seed of config.json must agree with deploy.pt's own metadata.
def test_a_run_whose_config_disagrees_with_its_checkpoint_is_refused(cohort, tmp_path, capsys):
    data, runs, scored = cohort
    relabelled = tmp_path / "future-recon-seed0"
    shutil.copytree(runs / PAIR[1], relabelled)
    record = json.loads((relabelled / "config.json").read_text())
    record["config"]["seed"] = 1  # deploy.pt says seed 0
    (relabelled / "config.json").write_text(json.dumps(record))
    err = _one_line_refusal(capsys, _eval(data, runs, tmp_path / "o",
                                          run_dirs=[str(runs / PAIR[0]), str(relabelled)]))
    assert "seed" in err and "deploy.pt" in err and "future-recon-seed0" in err
    record["config"]["seed"], record["config"]["method"] = 0, "cs-jepa"
    (relabelled / "config.json").write_text(json.dumps(record))
    err = _one_line_refusal(capsys, _eval(data, runs, tmp_path / "o", "--score-only",
                                          run_dirs=[str(relabelled)]))
    assert "method" in err and "deploy.pt" in err


# Defect 6: the label variance is taken over exactly the scored frames.
@dataclass
class _Episode:
    labels: np.ndarray  # [T, 10]
    active: np.ndarray  # [T, N]

    @property
    def n_steps(self) -> int:
        return self.labels.shape[0]


class _Split:
    def __init__(self, episodes):
        self._episodes = episodes
        self.episodes = list(range(len(episodes)))

    def load(self, i):
        return self._episodes[i]


class _Dataset:
    def __init__(self, splits):
        self._splits = splits
        self.splits = list(splits)

    def split(self, name):
        return self._splits[name]


def test_label_variance_uses_only_the_scored_target_frames():
    n_frames = 40
    labels = np.zeros((n_frames, 10))
    labels[:4, 7] = 1.0  # like collision_fraction: non-zero only in frames 0-3, which are never scored
    labels[:, 0] = np.arange(n_frames)  # the frame index
    active = np.ones((n_frames, 3), dtype=bool)
    active[19] = False  # no robot active at t = 19: that window is skipped by the endpoints
    dataset = _Dataset({"id_test": _Split([_Episode(labels, active)])})
    spread = evaluate_runs.label_spread(evaluate_runs.LabelSource(dataset, 4, 4), ["id_test"], np.ones(10), list(range(10)))
    # windows end at t = 15, 19, ..., 35 (stride 4, last t = T-1-4); t = 19 has no active robot;
    # the targets are frames t + 4
    scored = np.array([15, 23, 27, 31, 35]) + 4
    assert spread["id_test"][7] == 0.0
    assert spread["id_test"][0] == pytest.approx(np.var(scored))
    assert spread["equal_weighted"] == spread["id_test"]


def test_reported_label_variance_matches_the_scored_frames_of_the_dataset(cohort):
    from training.data import open_dataset
    from training.eval.scales import fixed_scales

    data, _, scored = cohort
    results = json.loads((scored / "results.json").read_text())
    split = open_dataset(data).split("id_test")
    rows = []
    for i in range(len(split)):
        episode = split.load(i)
        ends = np.arange(15, episode.n_steps - 4, 4)  # smoke preset: stride 4; horizons (2, 4)
        ends = ends[np.asarray(episode.active)[ends].any(axis=1)]
        rows.append(np.asarray(episode.labels, dtype=np.float64)[ends + 4])
    expected = (np.concatenate(rows) / fixed_scales(open_dataset(data).manifest["config"])).var(axis=0)
    np.testing.assert_allclose(results["label_variance_in_scale_units"]["id_test"], expected, rtol=1e-12)


def test_reported_constant_probe_is_the_label_mean_of_the_recorded_draws(cohort):
    """The constant probe of ``results.json``, re-derived from the dataset files, the recorded draws
    and the smoke protocol (stride 4, windows t = 15 .. T-5, labels of t+4)."""
    from training.data import open_dataset
    from training.eval.scales import fixed_scales

    data, _, scored = cohort
    results = json.loads((scored / "results.json").read_text())
    dataset = open_dataset(data)
    scales = fixed_scales(dataset.manifest["config"])  # the dataset's world's

    def scored_windows(episode):
        ends = np.arange(15, episode.n_steps - 4, 4)
        active = np.asarray(episode.active)[ends]  # [W, N]
        return active, np.asarray(episode.labels, dtype=np.float64)[ends + 4]  # [W, 10]

    pool = dataset.split("train")
    position = {int(m.index): p for p, m in enumerate(pool.episodes)}
    family = dataset.split("id_test")
    budgets = results["config"]["budgets"]
    by_budget = np.zeros((len(budgets), len(results["draws"])))
    for d, draw in enumerate(results["draws"]):
        for k, budget in enumerate(budgets):
            rows = [np.repeat(labels, active.sum(axis=1), axis=0)  # one row per active robot
                    for active, labels in map(scored_windows, (pool.load(position[i]) for i in draw["subsets"][str(budget)]))]
            constant = np.concatenate(rows).mean(axis=0)  # [10]
            per_task: dict[str, list[float]] = {}
            for i, meta in enumerate(family.episodes):
                active, labels = scored_windows(family.load(i))
                error = (((constant - labels) / scales) ** 2).mean(axis=1)[active.any(axis=1)]  # [W_valid]
                per_task.setdefault(meta.task, []).append(error.mean())
            by_budget[k, d] = np.mean([np.mean(v) for v in per_task.values()])
    reported = results["constant_probe"]["acc"]
    np.testing.assert_allclose(reported["id_test"]["by_budget"], by_budget.mean(axis=1), rtol=1e-6)
    assert reported["equal_weighted"]["auc"] == pytest.approx(reported["id_test"]["auc"], rel=1e-12)
    table = (scored / "table.md").read_text()
    assert "| Constant probe (label mean) |" in table and "Accuracy AUC against the constant probe" in table


# Defect 7: non-finite point-mass parameters are refused before anything is simulated.
@pytest.mark.parametrize("value", ["NaN", "1e400", "-Infinity", "[1, NaN]"])
def test_non_finite_pointmass_values_are_refused_up_front(tmp_path, capsys, value):
    out = tmp_path / "ds"
    code = cli_data.main(["--preset", "smoke", "--out", str(out), "--no-progress", "--pointmass", f"dt={value}"])
    err = _one_line_refusal(capsys, code)
    assert "'dt'" in err and "finite" in err
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ConfigError, match="finite"):
        DataConfig(pointmass={"dt": float("nan")}).validate()
