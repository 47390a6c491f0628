"""swarm-experiment: what counts as finished or up to date, and which changed settings a rerun
refuses."""

from __future__ import annotations

import json


def test_evaluation_is_redone_when_a_run_or_the_config_changed(tmp_path):
    """A retrained run (new deploy.pt) or another eval config makes the evaluation out of date."""
    from training.checkpointing import file_sha256
    from training.cli_experiment import _eval_up_to_date
    from training.eval.pipeline import preset

    run = tmp_path / "runs" / "cs-jepa-seed0"
    run.mkdir(parents=True)
    (run / "deploy.pt").write_bytes(b"first")
    eval_dir = tmp_path / "eval"
    eval_dir.mkdir()
    for name in ("table.md", "learning_curve.png", "auc_reduction.png", "seed_effects.png"):
        (eval_dir / name).write_bytes(b"x")

    def write_results(config):
        (eval_dir / "results.json").write_text(json.dumps({
            "config": config, "runs": {run.name: {"path": str(run.resolve()),
                                                  "deploy_sha256": file_sha256(run / "deploy.pt")}}}))

    write_results(preset("smoke").to_dict())
    assert _eval_up_to_date(eval_dir, [run], "smoke")
    (run / "deploy.pt").write_bytes(b"retrained")
    assert not _eval_up_to_date(eval_dir, [run], "smoke")
    write_results(preset("smoke").to_dict())
    assert _eval_up_to_date(eval_dir, [run], "smoke")
    assert not _eval_up_to_date(eval_dir, [run], "paper")
    write_results({**preset("smoke").to_dict(), "ridge_alpha": 1.0})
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
    from training.cli_experiment import _run_finished

    run = tmp_path / "cs-jepa-seed0"
    run.mkdir()
    (run / "deploy.pt").write_bytes(b"deploy")
    assert not _run_finished(run)
    (run / "config.json").write_text("{}")
    assert _run_finished(run)
