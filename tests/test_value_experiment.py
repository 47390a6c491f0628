"""swarm-experiment value end to end on the smoke preset: report, resume, refusals."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from training import cli_experiment
from training.label_efficiency import LabelEfficiencyRequest, label_efficiency
from training.value.endpoints import ValueRows


@pytest.fixture(scope="module")
def cohort(tmp_path_factory) -> Path:
    """A smoke label-efficiency cohort of two seeds, one stage-1 epoch each, not evaluated."""
    root = tmp_path_factory.mktemp("value") / "cohort"
    label_efficiency(LabelEfficiencyRequest(seeds=2, out=str(root), preset="smoke", progress=False,
                                            stage1_set=("epochs=1",), evaluate=False), lambda line: None)
    return root


def _value(out: Path, cohort: Path, *extra: str) -> int:
    return cli_experiment.main(["value", "--preset", "smoke", "--seeds", "2", "--out", str(out),
                                "--cohort", str(cohort), "--no-progress", "-q", *extra])


def test_value_study_reports_every_scope_and_resumes_to_the_same_table(cohort, tmp_path):
    out = tmp_path / "value"
    assert _value(out, cohort) == 0
    table = (out / "report" / "table.md").read_text()
    for scope in ("Overall", "N=8"):
        assert scope in table
    assert ".01553" in table  # the paper's Table IV beside ours
    results = json.loads((out / "report" / "results.json").read_text())
    assert set(results["scopes"]) >= {"overall", "n6", "n8", "n10"}
    rows = ValueRows.load(out / "runs" / "cs-jepa-seed0" / "test_rows.npz")
    assert len(set(rows.plan.tolist())) == 25 and rows.u_hat.shape == rows.u_true.shape
    # a run killed before it finished (no endpoints.json) is run again and gives the same numbers
    first = json.loads((out / "runs" / "future-recon-seed1" / "endpoints.json").read_text())["endpoints"]
    (out / "runs" / "future-recon-seed1" / "endpoints.json").unlink()
    shutil.rmtree(out / "report")
    assert _value(out, cohort) == 0
    again = json.loads((out / "runs" / "future-recon-seed1" / "endpoints.json").read_text())["endpoints"]
    assert again == first
    assert (out / "report" / "table.md").read_text() == table


def test_other_settings_in_the_same_folder_are_refused(cohort, tmp_path, capsys):
    out = tmp_path / "value"
    (out).mkdir()
    (out / "experiment.json").write_text(json.dumps({"experiment": "value", "preset": "smoke",
                                                     "cohort": str(cohort), "value_overrides": []}))
    assert _value(out, cohort, "--set", "epochs=3") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "other settings" in err[0] and "value_overrides" in err[0]


def test_a_cohort_of_another_world_and_bad_settings_are_one_line_errors(cohort, tmp_path, capsys):
    assert _value(tmp_path / "a", cohort, "--set", "epochs=0") == 2
    assert "epochs must be >= 1" in capsys.readouterr().err
    assert cli_experiment.main(["value", "--preset", "paper-v1", "--seeds", "2", "--out", str(tmp_path / "b"),
                                "--cohort", str(cohort), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "world v2" in err[0] and "world v1" in err[0]
    assert _value(tmp_path / "c", tmp_path / "missing") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the cohort lacks" in err[0] and "label-efficiency" in err[0]
