"""training.eval.compare: two evaluations of the same seeds, contrasted seed by seed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from swarm_common.cli import UsageError
from training.eval.compare import compare, load_results, main

RESULTS = Path(__file__).resolve().parents[1] / "results" / "replication"


@pytest.fixture(scope="module")
def cohort():
    return load_results(RESULTS / "eval"), load_results(RESULTS / "eval_ridge_alpha10" / "results.json")


def test_an_evaluation_against_itself_gives_its_own_effects_and_no_change(cohort):
    base, _ = cohort
    same = compare(base, base)
    assert same["seeds"] == list(range(12))
    for kind in ("z", "h"):
        for metric in ("acc", "agr"):
            for group, e in same["effects"][kind][metric].items():
                # The contrast is exactly swarm-eval's own paired effect (same statistics settings).
                assert e["base"] == e["other"] == base["effects"][kind][metric][group]["auc"]
                assert e["change"]["mean"] == 0 and e["change"]["p_value"] == 1.0
                assert e["cs-jepa improvement"]["mean"] == e["future-recon improvement"]["mean"] == 0


def test_change_and_improvements_are_per_seed_differences_of_the_two_results(cohort):
    base, other = cohort
    seeds = [0, 1, 2, 3]
    result = compare(base, other, seeds)
    e = result["effects"]["z"]["acc"]["equal_weighted"]

    def auc(results, method):
        by_seed = {p["seed"]: p[method] for p in results["pairs"]}
        return np.array([results["per_run"][by_seed[s]]["z"]["acc"]["equal_weighted"]["auc"] for s in seeds])

    contrast = {name: auc(r, "future-recon") - auc(r, "cs-jepa") for name, r in (("base", base), ("other", other))}
    assert e["base"]["deltas"] == pytest.approx(contrast["base"].tolist(), abs=0)
    assert e["change"]["deltas"] == pytest.approx((contrast["other"] - contrast["base"]).tolist(), abs=0)
    assert e["cs-jepa improvement"]["deltas"] == pytest.approx((auc(base, "cs-jepa") - auc(other, "cs-jepa")).tolist(),
                                                               abs=0)
    # alpha = 10 lowers both methods' error in every seed (results/REPORT.md, section 3).
    assert e["cs-jepa improvement"]["n_favourable"] == e["future-recon improvement"]["n_favourable"] == 4
    assert e["change"]["n_seeds"] == 4 and e["change"]["p_value"] >= 2 / 2**4  # the exact test's floor
    assert result["notes"] == []


def test_results_over_different_quantities_are_compared_with_a_note():
    text = (RESULTS / "comparisons" / "eval_no_cluster_count.md").read_text()
    result = compare(load_results(RESULTS / "eval"), load_results(RESULTS / "eval_no_cluster_count"))
    assert len(result["notes"]) == 1 and "cluster_count in one only" in result["notes"][0]
    assert result["notes"][0] in text  # the committed comparison says so too


def test_results_scaled_differently_are_compared_with_a_note(cohort):
    base = cohort[0]
    other = {**base, "config": {**base["config"], "quantity_scaling": "label_variance"}}
    result = compare(base, other, seeds=[0, 1])
    assert len(result["notes"]) == 1 and "(fixed vs label_variance)" in result["notes"][0]
    assert compare(base, {**base, "config": {**base["config"], "quantity_scaling": "fixed"}})["notes"] == []


def test_mismatched_results_are_refused(cohort):
    base, other = cohort
    with pytest.raises(UsageError, match="seed 12 has no pair in BASE"):
        compare(base, other, [0, 12])
    with pytest.raises(UsageError, match="different datasets"):
        compare(base, {**other, "dataset_manifest_sha256": "f" * 64})
    with pytest.raises(UsageError, match="different families"):
        compare(base, {**other, "config": {**other["config"], "families": ["id_test"]}})
    with pytest.raises(UsageError, match="share no seed"):
        compare(base, {**other, "pairs": [{**p, "seed": p["seed"] + 100} for p in other["pairs"]]})


def test_cli_writes_markdown_and_json_and_refuses_bad_input_in_one_line(tmp_path, capsys):
    out = tmp_path / "cmp" / "alpha10"
    assert main([str(RESULTS / "eval"), str(RESULTS / "eval_ridge_alpha10"), "--seeds", "0,1,2", "--out", str(out)]) == 0
    text = (tmp_path / "cmp" / "alpha10.md").read_text()
    assert text.startswith("# eval_ridge_alpha10 against eval") and "| Equal-weighted |" in text
    record = json.loads((tmp_path / "cmp" / "alpha10.json").read_text())
    assert record["seeds"] == [0, 1, 2] and record["base"] == str((RESULTS / "eval").resolve())
    capsys.readouterr()
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    for argv in ([str(broken), str(RESULTS / "eval")], [str(RESULTS / "eval"), str(RESULTS / "eval"), "--seeds", "a"],
                 [str(RESULTS / "eval"), str(RESULTS / "eval"), "--seeds", "1,1"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err, err
