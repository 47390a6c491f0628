"""The fault matrix's paired statistics and report on synthetic episode rows with known answers."""
from __future__ import annotations

import numpy as np
import pytest

from training.faults.report import table_markdown
from training.faults.settings import condition_item, faults_config
from training.config import ConfigError
from training.faults.study import faults_study, seed_means

SEEDS = [0, 1, 2, 3]
CS_UTILITY = {0: 0.30, 1: 0.32, 2: 0.28, 3: 0.26}  # per seed, every episode
FR_UTILITY = {0: 0.29, 1: 0.30, 2: 0.29, 3: 0.25}  # deltas +.01 +.02 -.01 +.01
NOMINAL_UTILITY = 0.20


def _row(controller, seed, n, condition, episode, utility, collisions=0, agree=None, disagree=None):
    return {"controller": controller, "seed": seed, "robots": n, "condition": condition, "episode": episode,
            "utility": utility, "task_score": utility / 2, "connectivity": 1.0, "collision_fraction": 0.0,
            "collision_frames": collisions, "near_collision_frames": 2 * collisions,
            "all_agree": agree, "pairwise_disagreement": disagree}


@pytest.fixture(scope="module")
def rows():
    out = []
    for n in (8, 16):
        for condition in ("clean", "loss"):
            for episode in range(2):
                out.append(_row("nominal", None, n, condition, episode, NOMINAL_UTILITY, collisions=1))
                for s in SEEDS:
                    out.append(_row("cs-jepa", s, n, condition, episode, CS_UTILITY[s], agree=0.6, disagree=0.1))
                    out.append(_row("future-recon", s, n, condition, episode, FR_UTILITY[s], collisions=s % 2,
                                    agree=0.5, disagree=0.2 if s else 0.05))
    return out


@pytest.fixture(scope="module")
def study(rows):
    return faults_study(rows, SEEDS, ["future-recon", "nominal"], n_resamples=2000, seed=0)


def test_paired_deltas_favourable_counts_and_exact_p(study):
    e = study["scopes"]["pooled"]["utility"]["effects"]["future-recon"]
    np.testing.assert_allclose(e["deltas"], [0.01, 0.02, -0.01, 0.01], atol=1e-12)
    assert e["mean"] == pytest.approx(0.0075) and e["n_favourable"] == 3 and e["n_seeds"] == 4
    # sign patterns of (.01, .02, .01, .01) with |mean| >= .0075: 8 of 16 (exact sign flip)
    assert e["p_value"] == pytest.approx(8 / 16)
    nominal = study["scopes"]["pooled"]["utility"]["effects"]["nominal"]
    np.testing.assert_allclose(nominal["deltas"], [CS_UTILITY[s] - NOMINAL_UTILITY for s in SEEDS])
    assert nominal["n_favourable"] == 4 and nominal["p_value"] == pytest.approx(2 / 16)
    assert nominal["ci_low"] <= nominal["mean"] <= nominal["ci_high"]


def test_scopes_and_lower_is_better(study, rows):
    assert list(study["scopes"]) == ["pooled", "condition:clean", "condition:loss", "n8", "n16"]
    frames = study["scopes"]["n8"]["collision_frames"]["effects"]
    assert frames["nominal"]["n_favourable"] == 4  # CS-JEPA 0 collisions, nominal 1: fewer is favourable
    assert frames["future-recon"]["n_favourable"] == 2  # seeds 1 and 3
    disagree = study["agreement"]["pooled"]["pairwise_disagreement"]["effects"]["future-recon"]
    np.testing.assert_allclose(disagree["deltas"], [0.05, -0.1, -0.1, -0.1])
    assert disagree["n_favourable"] == 3
    assert "nominal" not in study["agreement"]["pooled"]["all_agree"]["mean"]
    np.testing.assert_allclose(seed_means(rows, "nominal", SEEDS, "utility", {"condition": "loss"}),
                               [NOMINAL_UTILITY] * 4)


def test_table_has_paper_numbers_and_every_row(study, rows):
    table = table_markdown(study, rows)
    assert "+.02088 [.00490, .03606]" in table and "12/16" in table and "+.14472" in table
    for needle in ("| Pooled | Composite utility | Future-Recon", "| loss | Task score | Nominal", "| N = 16 |",
                   "| Nominal | 8 | 8 | 8 | 16 |"):
        assert needle in table, needle


def test_rows_twice_and_too_few_seeds_are_errors(rows):
    with pytest.raises(ValueError, match="twice"):
        faults_study([*rows, rows[0]], SEEDS, ["nominal"])
    with pytest.raises(ValueError, match="2 outer seeds"):
        faults_study(rows, [0], ["nominal"])


def test_settings_overrides_and_refusals():
    cfg = faults_config("smoke", ("steps=30", "conditions=clean,loss", "run_set=loss:fault.loss_prob=0.3,graph=ring"))
    assert cfg.steps == 30 and cfg.run_items("loss") == ["fault.loss_prob=0.3", "graph=ring"]
    assert cfg.run_items("clean") == ["graph=ring"]
    assert condition_item("absent=1") == (None, "absent=1")
    for bad in ("robots=8,8", "controllers=nominal,future-recon", "run_set=robots=3", "clock=fast", "episodes=0",
                "run_set=burst:fault.burst=true"):
        with pytest.raises(ConfigError):
            faults_config("paper", (bad, "trajectory=false"))
