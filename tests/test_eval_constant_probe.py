"""The constant probe (``training.eval.constant_probe``): the floor of every probe's accuracy.

Re-derived with plain loops from its definition: per (budget, draw), the mean label over every
active robot of every window of the labelled episodes, predicted by every robot of every scored
window and scored with the paper's equation 8."""

from __future__ import annotations

import numpy as np
import pytest

from training.eval.constant_probe import constant_probe_scores, constant_probe_summary
from training.eval.pipeline import EvalConfig, make_draws, score_run
from test_eval_endpoints import Pred
from test_eval_reference import SCALES, UnevenSource, ref_log_trapezoid_weights, ref_window

FAMILIES = ("id_test", "ring")


def ref_constant(source, cfg):
    """group -> (E_k [K], AUC, per-quantity AUC [Q]) of the constant probe, by loops."""
    draws = [d.subsets for d in make_draws(source, cfg)]
    pool = {m.index: p for p, m in enumerate(source.episodes(cfg.label_split))}
    constants = np.zeros((len(cfg.budgets), len(draws), 10))
    for ki, k in enumerate(cfg.budgets):
        for di, subsets in enumerate(draws):
            rows = []
            for ep in subsets[k]:
                p = source.predict(cfg.label_split, pool[ep])
                for w in range(p.active.shape[0]):
                    rows += [p.labels[w].astype(float)] * int(p.active[w].sum())  # one row per active robot
            constants[ki, di] = np.mean(rows, axis=0)
    weights = ref_log_trapezoid_weights(cfg.budgets)
    out, per_family = {}, []
    for fam in cfg.families:
        by_task: dict[str, list] = {}
        for pos, m in enumerate(source.episodes(fam)):
            p = source.predict(fam, pos)
            a = np.zeros_like(constants)
            for ki in range(len(cfg.budgets)):
                for di in range(len(draws)):
                    yhat = np.broadcast_to(constants[ki, di], (p.active.shape[1], 10))  # every robot alike
                    vals = [ref_window(yhat, p.active[w], p.labels[w].astype(float), SCALES)
                            for w in range(p.active.shape[0])]
                    vals = [v for v in vals if v is not None]
                    a[ki, di] = np.mean([v[0] for v in vals], axis=0)
                    assert np.abs([v[1] for v in vals]).max() < 1e-24  # a constant agrees with itself (centroid rounding)
            by_task.setdefault(m.task, []).append(a)
        tb = np.mean([np.mean(v, axis=0) for v in by_task.values()], axis=0)  # [K, Dr, Q]
        per_family.append(tb)
        out[fam] = tb
    out["equal_weighted"] = np.mean(per_family, axis=0)
    return {g: (tb.mean(axis=(1, 2)), float(weights @ tb.mean(axis=(1, 2))), weights @ tb.mean(axis=1))
            for g, tb in out.items()}


def test_constant_probe_matches_the_reference_by_loops():
    cfg = EvalConfig(families=FAMILIES, n_draws=3)
    source = UnevenSource(3, 0.5, FAMILIES)
    got = constant_probe_summary(constant_probe_scores(source, cfg, SCALES), cfg)
    for group, (e_k, auc, per_quantity) in ref_constant(source, cfg).items():
        np.testing.assert_allclose(got[group]["by_budget"], e_k, rtol=1e-9)
        assert got[group]["auc"] == pytest.approx(auc, rel=1e-9)
        np.testing.assert_allclose(got[group]["per_quantity_auc"], per_quantity, rtol=1e-9)


def test_constant_probe_drops_the_features_and_ignores_the_probe_family():
    cfg = EvalConfig(families=FAMILIES, n_draws=2)
    # UnevenSource draws its labels before its features: same seed, same labels, other features
    quiet = constant_probe_summary(constant_probe_scores(UnevenSource(4, 0.1, FAMILIES), cfg, SCALES), cfg)
    loud = constant_probe_summary(constant_probe_scores(UnevenSource(4, 3.0, FAMILIES), cfg, SCALES), cfg)
    fourier = EvalConfig(families=FAMILIES, n_draws=2, probe_features="random_fourier", fourier_features=16)
    mapped = constant_probe_summary(constant_probe_scores(UnevenSource(4, 3.0, FAMILIES), fourier, SCALES), fourier)
    for group in (*FAMILIES, "equal_weighted"):
        assert loud[group]["per_quantity_auc"] == pytest.approx(quiet[group]["per_quantity_auc"], rel=1e-12)
        assert mapped[group]["per_quantity_auc"] == pytest.approx(quiet[group]["per_quantity_auc"], rel=1e-12)


class ConstantFeatures(UnevenSource):
    """The same episodes with features that are one value for every row: the ridge drops them."""

    def predict(self, split, pos):
        p = super().predict(split, pos)
        z = np.full(p.z_hat.shape, 7.5, dtype=np.float32)
        return Pred(z, np.full(p.h.shape, -2.0, dtype=np.float32), p.active, p.labels, p.task)


def test_a_ridge_probe_on_constant_features_is_the_constant_probe():
    cfg = EvalConfig(families=FAMILIES, n_draws=2)
    ridge = score_run(ConstantFeatures(5, 0.5, FAMILIES), cfg, SCALES)
    constant = constant_probe_scores(UnevenSource(5, 0.5, FAMILIES), cfg, SCALES)
    for fam in FAMILIES:
        np.testing.assert_allclose(ridge.acc[fam], constant.acc[fam], rtol=1e-9)
        assert constant.tasks[fam] == ridge.tasks[fam]


def test_quantity_weights_and_kept_quantities_reduce_the_constant_like_a_run():
    cfg = EvalConfig(families=FAMILIES, n_draws=2)
    scores = constant_probe_scores(UnevenSource(6, 0.5, FAMILIES), cfg, SCALES)
    plain = constant_probe_summary(scores, cfg)
    kept = [0, 3, 9]
    weights = {"acc": np.array([2.0, 0.5, 4.0]), "agr": np.ones(3)}
    reduced = constant_probe_summary(scores, cfg, kept, weights)
    for group in (*FAMILIES, "equal_weighted"):
        expected = np.asarray(plain[group]["per_quantity_auc"])[kept] * weights["acc"]
        np.testing.assert_allclose(reduced[group]["per_quantity_auc"], expected, rtol=1e-12)
        assert reduced[group]["auc"] == pytest.approx(expected.mean(), rel=1e-12)
