"""End to end: ``swarm-experiment label-efficiency --preset smoke`` (subprocess), resume, refusals."""

import importlib.util
import json
import resource
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

_NEEDED = ("training.cli_data", "training.cli_train", "training.stage0", "training.stage1", "training.predict",
           "training.data", "physics_server.collective", "agents")
_MISSING = [m for m in _NEEDED if importlib.util.find_spec(m) is None]
pytestmark = pytest.mark.skipif(bool(_MISSING), reason=f"pipeline parts not built yet: {', '.join(_MISSING)}")


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    root = tmp_path_factory.mktemp("experiment")
    cmd = [sys.executable, "-m", "training.cli_experiment", "label-efficiency", "--seeds", "2",
           "--preset", "smoke", "--out", str(root), "--no-progress"]
    start, cpu = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    # The first run trains the four stage-1 runs as two child processes (--jobs 2); the rerun below
    # uses the default in-process path, so both paths are exercised.
    done = subprocess.run([*cmd, "--jobs", "2"], capture_output=True, text=True, timeout=900)
    first_s = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    # Wall time depends on machine load; CPU seconds say what CI (2 free cores) will need.
    print(f"smoke experiment: {first_s:.1f} s wall, "
          f"{after.ru_utime + after.ru_stime - cpu.ru_utime - cpu.ru_stime:.1f} s CPU")
    assert done.returncode == 0, done.stderr[-3000:]
    return root, cmd, first_s


@pytest.mark.timeout(1200)
def test_smoke_experiment_runs_end_to_end_and_resumes(experiment):
    root, cmd, _ = experiment
    eval_dir = root / "eval"
    results = json.loads((eval_dir / "results.json").read_text())
    assert sorted(results["runs"]) == ["cs-jepa-seed0", "cs-jepa-seed1", "future-recon-seed0", "future-recon-seed1"]
    assert [p["seed"] for p in results["pairs"]] == [0, 1]
    assert len(results["dataset_manifest_sha256"]) == 64
    for kind in ("z", "h"):
        for metric in ("acc", "agr"):
            effect = results["effects"][kind][metric]["equal_weighted"]["auc"]
            assert effect["n_seeds"] == 2 and effect["ci_low"] <= effect["mean"] <= effect["ci_high"]
    per_run = results["per_run"]["cs-jepa-seed0"]["z"]["acc"]["size_ood"]
    assert len(per_run["by_budget_draw"]) == 3 and len(per_run["per_quantity_auc"]) == 10
    assert all(len(d["subsets"]["8"]) == 8 for d in results["draws"])
    table = (eval_dir / "table.md").read_text()
    assert "| Equal-weighted |" in table
    # the three quantity views, and the oracle rows with the experiment's own stage 0 (ROOT/stage0)
    assert list(results["quantity_views"]["views"]) == ["fixed", "unit", "label_variance"]
    assert results["oracle"]["rows"] == ["persistence_t4", "paper_R", "paper_Z", "paper_y_t"]
    assert "## Quantity views" in table and "| Oracle: paper probe on true Z(t+4) |" in table
    for name in ("learning_curve.png", "auc_reduction.png", "seed_effects.png"):
        assert (eval_dir / name).stat().st_size > 5000
    stamps = {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file() and p.name != "timings.jsonl"}
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stderr.count("skipped") == 7  # data, stage 0, 4 stage-1 runs, evaluation
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps  # nothing was rewritten


@pytest.mark.timeout(600)
def test_eval_uses_its_cache_and_refuses_bad_runs(experiment, tmp_path, capsys):
    from training import cli_eval

    root, _, _ = experiment
    data, runs = root / "data", root / "runs"
    pair = [str(runs / "cs-jepa-seed0"), str(runs / "future-recon-seed0")]
    out = tmp_path / "eval"
    shutil.copytree(root / "eval" / "cache", out / "cache")
    assert cli_eval.main(["--data", str(data), "--runs", *pair, "--out", str(out), "--preset", "smoke",
                          "--no-progress"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert all(meta["from_cache"] for meta in results["runs"].values())
    full = json.loads((root / "eval" / "results.json").read_text())
    assert results["per_run"]["cs-jepa-seed0"] == full["per_run"]["cs-jepa-seed0"]

    def refused(run_dirs, *extra):
        capsys.readouterr()
        code = cli_eval.main(["--data", str(data), "--runs", *run_dirs, "--out", str(tmp_path / "x"),
                              "--preset", "smoke", "--no-progress", *extra])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
        return err

    assert "not a folder" in refused([str(tmp_path / "missing"), pair[1]])
    corrupt = tmp_path / "corrupt-run"
    shutil.copytree(runs / "cs-jepa-seed1", corrupt)
    (corrupt / "deploy.pt").write_bytes(b"not a checkpoint")
    assert "cannot load" in refused([str(corrupt), str(runs / "future-recon-seed1")])
    other_data = tmp_path / "other-data-run"
    shutil.copytree(runs / "cs-jepa-seed1", other_data)
    record = json.loads((other_data / "config.json").read_text())
    record["dataset_manifest_sha256"] = "f" * 64
    (other_data / "config.json").write_text(json.dumps(record))
    assert "not this dataset" in refused([str(other_data), str(runs / "future-recon-seed1")])
    other_stage0 = tmp_path / "other-stage0-run"
    shutil.copytree(runs / "cs-jepa-seed1", other_stage0)
    record = json.loads((other_stage0 / "config.json").read_text())
    record["stage0_sha256"] = "e" * 64
    (other_stage0 / "config.json").write_text(json.dumps(record))
    assert "different stage-0" in refused([str(other_stage0), str(runs / "future-recon-seed1")])
    assert "no future-recon partner" in refused([pair[0]])
    assert "known key" in refused(pair, "--set", "alpha=1")
    assert "unknown quantity nope" in refused(pair, "--set", "exclude_quantities=nope")
    # The sensitivity analysis reuses the cache: same runs, nine quantities, nothing rescored.
    cut = tmp_path / "no-cluster-count"
    shutil.copytree(out / "cache", cut / "cache")
    assert cli_eval.main(["--data", str(data), "--runs", *pair, "--out", str(cut), "--preset", "smoke",
                          "--no-progress", "--set", "exclude_quantities=cluster_count"]) == 0
    nine = json.loads((cut / "results.json").read_text())
    assert all(meta["from_cache"] for meta in nine["runs"].values())
    assert len(nine["quantity_names"]) == 9 and "cluster_count" not in nine["quantity_names"]
    per_q = full["per_run"]["cs-jepa-seed0"]["z"]["acc"]["equal_weighted"]["per_quantity_auc"]
    kept = [v for name, v in zip(full["quantity_names"], per_q) if name != "cluster_count"]
    assert nine["per_run"]["cs-jepa-seed0"]["z"]["acc"]["equal_weighted"]["auc"] == pytest.approx(np.mean(kept))
    assert "left out: cluster_count" in (cut / "table.md").read_text()
    assert "exclude_quantities = cluster_count (paper: none)" in nine["protocol_deviations"]
    assert "window_stride = 4 (paper: 1)" in nine["protocol_deviations"]  # the smoke preset is no paper run
    assert "stage-1 training epochs = 3 (paper: 50)" in nine["protocol_deviations"]  # nor its training
    spread = nine["label_variance_in_scale_units"]
    assert set(spread) == {"id_test", "ring", "mutual_knn", "size_ood", "equal_weighted"}
    assert len(spread["equal_weighted"]) == 9 and all(v >= 0 for v in spread["equal_weighted"])
    assert spread["equal_weighted"] == pytest.approx(np.mean([spread[f] for f in spread if f != "equal_weighted"],
                                                             axis=0).tolist())
    assert "error" in refused(pair, "--stride", "0")


def test_score_only_caches_one_run_for_a_later_paired_report(experiment, tmp_path):
    """A cohort's runs can be scored as they finish; the paired report then reads the cache."""
    from training import cli_eval

    root, _, _ = experiment
    data, runs = root / "data", root / "runs"
    out = tmp_path / "eval"
    lone = [str(runs / "cs-jepa-seed0")]  # no partner: refused for a report, fine for scoring
    assert cli_eval.main(["--data", str(data), "--runs", *lone, "--out", str(out), "--preset", "smoke",
                          "--no-progress", "--score-only"]) == 0
    assert (out / "cache" / "cs-jepa-seed0.npz").is_file() and not (out / "results.json").exists()
    pair = [*lone, str(runs / "future-recon-seed0")]
    assert cli_eval.main(["--data", str(data), "--runs", *pair, "--out", str(out), "--preset", "smoke",
                          "--no-progress"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["runs"]["cs-jepa-seed0"]["from_cache"] and not results["runs"]["future-recon-seed0"]["from_cache"]
    full = json.loads((root / "eval" / "results.json").read_text())
    assert results["per_run"]["cs-jepa-seed0"] == full["per_run"]["cs-jepa-seed0"]
