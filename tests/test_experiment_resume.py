"""swarm-experiment: what counts as finished or up to date, and which changed settings a rerun
refuses."""

from __future__ import annotations

import json


def test_evaluation_is_redone_when_a_run_or_the_config_changed(tmp_path):
    """A retrained run (new deploy.pt) or another eval config makes the evaluation out of date."""
    from training.checkpointing import file_sha256
    from training.label_efficiency import _eval_up_to_date
    from training.eval.pipeline import preset

    run = tmp_path / "runs" / "cs-jepa-seed0"
    run.mkdir(parents=True)
    (run / "deploy.pt").write_bytes(b"first")
    eval_dir = tmp_path / "eval"
    eval_dir.mkdir()
    for name in ("table.md", "learning_curve.png", "auc_reduction.png", "seed_effects.png"):
        (eval_dir / name).write_bytes(b"x")

    def write_results(config, views=True):
        (eval_dir / "results.json").write_text(json.dumps({
            "config": config, "runs": {run.name: {"path": str(run.resolve()),
                                                  "deploy_sha256": file_sha256(run / "deploy.pt")}},
            **({"quantity_views": {}, "oracle": {}} if views else {})}))

    write_results(preset("smoke").to_dict(), views=False)  # written before the views and oracle rows
    assert not _eval_up_to_date(eval_dir, [run], "smoke")
    write_results(preset("smoke").to_dict())
    assert _eval_up_to_date(eval_dir, [run], "smoke")
    (run / "deploy.pt").write_bytes(b"retrained")
    assert not _eval_up_to_date(eval_dir, [run], "smoke")
    write_results(preset("smoke").to_dict())
    assert _eval_up_to_date(eval_dir, [run], "smoke")
    assert not _eval_up_to_date(eval_dir, [run], "paper")
    write_results({**preset("smoke").to_dict(), "ridge_alpha": 1.0})
    assert not _eval_up_to_date(eval_dir, [run], "smoke")
    older = preset("smoke").to_dict()
    del older["quantity_scaling"]  # a report written before the field existed is still this protocol
    write_results(older)
    assert _eval_up_to_date(eval_dir, [run], "smoke")
    write_results({**preset("smoke").to_dict(), "quantity_scaling": "label_variance"})
    assert not _eval_up_to_date(eval_dir, [run], "smoke")
    write_results({**preset("smoke").to_dict(), "no_such_field": 1})
    assert not _eval_up_to_date(eval_dir, [run], "smoke")


def test_a_rerun_with_only_another_stage0_seed_is_refused(tmp_path, monkeypatch, capsys):
    """The stage-0 seed alone is locked too (not only together with the data seed)."""
    from test_eval_cli_robustness import _stub_steps
    from training import cli_experiment

    root = tmp_path / "exp"
    root.mkdir()
    (root / "experiment.json").write_text(json.dumps({"experiment": "label-efficiency", "preset": "smoke",
                                                      "data_seed": 0, "stage0_seed": 0, "seeds": [0]}))
    calls: list[str] = []
    _stub_steps(monkeypatch, calls)
    code = cli_experiment.main(["label-efficiency", "--seeds", "1", "--preset", "smoke", "--out", str(root),
                                "--no-progress", "--stage0-seed", "3"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "--stage0-seed 0" in err and "--stage0-seed 3" in err and calls == []


def test_a_run_folder_without_config_json_is_not_finished(tmp_path):
    """A run folder holding only
    deploy.pt (config.json lost) must be re-run, not skipped, or swarm-eval refuses it later."""
    from training.label_efficiency import _run_finished

    run = tmp_path / "cs-jepa-seed0"
    run.mkdir()
    (run / "deploy.pt").write_bytes(b"deploy")
    assert not _run_finished(run)
    (run / "config.json").write_text("{}")
    assert _run_finished(run)


def _stub_recording_argv(monkeypatch, calls: list[str], argvs: dict[str, list[str]]) -> None:
    """``_stub_steps``, plus each training step's argv under its name."""
    from test_eval_cli_robustness import _stub_steps
    from training import cli_train

    _stub_steps(monkeypatch, calls)
    stub = cli_train.main

    def train_main(argv):
        argvs[f"{argv[0]} {argv[argv.index('--method') + 1] if '--method' in argv else ''}".strip()] = list(argv)
        return stub(argv)

    monkeypatch.setattr(cli_train, "main", train_main)


def _sets(argv: list[str]) -> list[str]:
    return [argv[i + 1] for i, arg in enumerate(argv) if arg == "--set"]


def test_stage_overrides_reach_every_training_step_and_are_locked(tmp_path, monkeypatch, capsys):
    """--stage0-set / --stage1-set become each step's --set, are recorded in experiment.json, and a
    rerun without them (or with others) is refused before any step; the same flags resume."""
    from test_eval_cli_robustness import _one_line_refusal
    from training import cli_experiment

    root = tmp_path / "exp"
    base = ["label-efficiency", "--seeds", "2", "--preset", "smoke", "--out", str(root), "--no-progress"]
    flags = ["--stage1-set", "epochs=5", "--stage1-set", "lr=1e-3", "--stage1-set", "horizons=2,4",
             "--stage0-set", "epochs=1"]
    calls: list[str] = []
    argvs: dict[str, list[str]] = {}
    _stub_recording_argv(monkeypatch, calls, argvs)
    assert cli_experiment.main([*base, *flags]) == 0
    assert _sets(argvs["stage0"]) == ["epochs=1"]
    # horizons=2,4 is the preset's own value: a no-op, so it is neither passed on nor recorded.
    assert _sets(argvs["stage1 cs-jepa"]) == _sets(argvs["stage1 future-recon"]) == ["epochs=5", "lr=0.001"]
    settings = json.loads((root / "experiment.json").read_text())
    assert settings["stage1_overrides"] == {"epochs": 5, "lr": 0.001}
    assert settings["stage0_overrides"] == {"epochs": 1}

    capsys.readouterr()
    calls.clear()
    for other in ([], ["--stage0-set", "epochs=1"], [*flags, "--stage1-set", "epochs=6"]):
        err = _one_line_refusal(capsys, cli_experiment.main([*base, *other]))
        assert "--stage1-set epochs=5 --stage1-set lr=0.001" in err and calls == [], err
    # The same overrides spelt otherwise are the same experiment: everything is skipped.
    assert cli_experiment.main([*base, "--stage1-set", "lr=0.001", "--stage1-set", "epochs=5",
                                "--stage0-set", "epochs=1"]) == 0
    assert calls == ["evaluation"]


def test_bad_stage_overrides_are_one_line_errors_before_anything_is_written(tmp_path, monkeypatch, capsys):
    from test_eval_cli_robustness import _one_line_refusal
    from training import cli_experiment

    root = tmp_path / "exp"
    calls: list[str] = []
    _stub_recording_argv(monkeypatch, calls, {})
    base = ["label-efficiency", "--seeds", "1", "--preset", "smoke", "--out", str(root), "--no-progress"]
    for flag, item, expected in (("--stage1-set", "epoch=100", "unknown stage1 config key: epoch"),
                                 ("--stage1-set", "epochs=many", "cannot parse 'many'"),
                                 ("--stage1-set", "lr=nan", "lr"),
                                 ("--stage1-set", "seed=3", "--seeds / --seed-offset"),
                                 ("--stage1-set", "method=cs-jepa", "it runs both methods"),
                                 ("--stage0-set", "seed=3", "--stage0-seed"),
                                 ("--stage1-set", "epochs", "key=value")):
        err = _one_line_refusal(capsys, cli_experiment.main([*base, flag, item]))
        assert flag in err and expected in err, err
    assert calls == [] and not root.exists()


def test_finished_artefacts_trained_otherwise_are_refused_and_matching_ones_reused(tmp_path, monkeypatch, capsys):
    """A finished stage 0 or run is skipped as done, so its recorded config must be what this
    experiment trains: a ROOT made before overrides existed (or with runs copied in) is checked."""
    from test_eval_cli_robustness import _one_line_refusal
    from training import cli_experiment
    from training.config import config_to_dict, preset

    root = tmp_path / "legacy"
    (root / "stage0").mkdir(parents=True)
    (root / "stage0" / "stage0.pt").write_bytes(b"stage0")
    (root / "stage0" / "stage0_config.json").write_text(json.dumps({"config": config_to_dict(preset("smoke", "stage0"))}))
    calls: list[str] = []
    _stub_recording_argv(monkeypatch, calls, {})
    base = ["label-efficiency", "--seeds", "1", "--preset", "smoke", "--out", str(root), "--no-progress"]
    err = _one_line_refusal(capsys, cli_experiment.main([*base, "--stage0-set", "epochs=1"]))
    assert "stage0 was trained with epochs = 2 (this experiment: 1)" in err, err
    assert calls == [] and not (root / "experiment.json").exists()

    # A finished 100-epoch run copied in is reused by an experiment that trains 100 epochs, and
    # refused by one that trains the preset's 3.
    run = root / "runs" / "cs-jepa-seed0"
    run.mkdir(parents=True)
    (run / "deploy.pt").write_bytes(b"deploy")
    stage1 = {**config_to_dict(preset("smoke", "stage1")), "epochs": 100, "seed": 0, "method": "cs-jepa"}
    (run / "config.json").write_text(json.dumps({"config": stage1}))
    err = _one_line_refusal(capsys, cli_experiment.main(base))
    assert "cs-jepa-seed0 was trained with epochs = 100 (this experiment: 3)" in err and calls == [], err
    assert cli_experiment.main([*base, "--stage1-set", "epochs=100"]) == 0
    assert calls == ["dataset", "stage1 future-recon", "evaluation"]  # stage 0 and the copied run reused
    assert json.loads((root / "experiment.json").read_text())["stage1_overrides"] == {"epochs": 100}
    # A run whose folder names another seed or method than it records is refused too.
    (run / "config.json").write_text(json.dumps({"config": {**stage1, "seed": 5}}))
    capsys.readouterr()
    err = _one_line_refusal(capsys, cli_experiment.main([*base, "--stage1-set", "epochs=100"]))
    assert "seed = 5 (this experiment: 0)" in err, err
