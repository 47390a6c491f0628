"""Independent reference computations of the label-efficiency measurement.

Everything here is re-derived from the paper ("Label efficiency and endpoints", eq. 8, the
log-budget AUC, paired outer-seed bootstrap, exact sign-flip test) with plain numpy loops, not
copied from ``training/eval``; the code under test must agree with it.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
import pytest

from training.eval.budgets import draw_label_subsets
from training.eval.cohort import ScoredRun, summarise_runs
from training.eval.pipeline import EvalConfig, make_draws, preset, score_run
from training.eval.probes import RidgeStats, fit_ridge
from training.eval.statistics import bootstrap_mean_ci, paired_effect, sign_flip_p_value
from test_eval_endpoints import Meta, Pred  # the episode metadata / prediction stand-ins

TASKS = ("flocking", "formation", "coverage")
SCALES = np.array([1, 1, 1, 0.25, 1, 1, 0.25, 0.1, 0.5, 1.0])


# ---------------------------------------------------------------- reference implementations


def ref_log_trapezoid_weights(budgets):
    """Trapezoid rule on x = log(budget), divided by the log span (paper: 'log-budget-span-normalized')."""
    x = np.log(np.asarray(budgets, dtype=float))
    w = np.zeros(len(x))
    for k in range(len(x) - 1):
        w[k] += (x[k + 1] - x[k]) / 2
        w[k + 1] += (x[k + 1] - x[k]) / 2
    return w / (x[-1] - x[0])


def ref_ridge(X, Y, alpha):
    """Ridge on training-row-standardised features, unpenalised intercept, via the SVD."""
    mu, sd = X.mean(0), X.std(0)
    Xs = (X - mu) / sd
    ym = Y.mean(0)
    U, s, Vt = np.linalg.svd(Xs, full_matrices=False)
    W = Vt.T @ ((s / (s ** 2 + alpha))[:, None] * (U.T @ (Y - ym)))
    return lambda F: ((F - mu) / sd) @ W + ym


def ref_window(yhat, active, y, s):
    """Paper eq. 8 for one window, by loops over the active robots: (acc[Q], agr[Q]) or None."""
    idx = [i for i in range(len(active)) if active[i]]
    if not idx:
        return None
    centroid = sum(yhat[i] for i in idx) / len(idx)
    acc = sum(((yhat[i] - y) / s) ** 2 for i in idx) / len(idx)
    agr = sum((yhat[i] - centroid) ** 2 for i in idx) / len(idx)
    return acc, agr


def ref_sign_flip(deltas):
    """Exact two-sided sign-flip p: share of the 2^n sign patterns with |sum| >= |observed sum|."""
    d = [float(x) for x in deltas]
    obs = abs(math.fsum(d))
    hits = sum(1 for s in itertools.product((1, -1), repeat=len(d))
               if abs(math.fsum(a * b for a, b in zip(s, d))) >= obs * (1 - 1e-9))
    return hits / 2 ** len(d)


def ref_percentile_bootstrap(values, n=200_000, conf=0.95, seed=123):
    v = np.asarray(values, dtype=float)
    means = v[np.random.default_rng(seed).integers(0, len(v), size=(n, len(v)))].mean(axis=1)
    return np.quantile(means, [(1 - conf) / 2, 1 - (1 - conf) / 2])


# ---------------------------------------------------------------- a deliberately uneven source


class UnevenSource:
    """Unequal episodes per task (1 / 2 / 4), different N and W per episode, an empty window,
    inactive robots, pool list order != index order, features with large offsets and scales."""

    def __init__(self, seed, noise, families):
        self.seed, self.noise = seed, noise
        pool = [Meta(i, t, n) for i, (t, n) in enumerate((t, n) for t in TASKS for n in (10, 18) for _ in range(4))]
        self.meta = {"train": [pool[p] for p in np.random.default_rng(7).permutation(len(pool))]}
        for f_i, fam in enumerate(families):
            ms = []
            for task, count in zip(TASKS, (1, 2, 4)):
                for c in range(count):
                    ms.append(Meta(100 + len(ms), task, (5, 9, 14)[(c + f_i) % 3]))
            self.meta[fam] = ms
        mix = np.random.default_rng(1000)
        self.pz, self.ph = mix.normal(size=(10, 20)), mix.normal(size=(10, 6))
        self.zscale, self.zoff = np.exp(mix.normal(0, 1.5, 20)), mix.normal(0, 30, 20)

    def episodes(self, split):
        return self.meta[split]

    def predict(self, split, pos):
        m = self.meta[split][pos]
        rng = np.random.default_rng([self.seed, m.index, len(split)])
        w = 4 + m.index % 3
        lab = rng.normal(size=(w, 10)) * np.linspace(0.2, 2, 10)
        z = (lab[:, None] @ self.pz + self.noise * rng.normal(size=(w, m.n_robots, 20))) * self.zscale + self.zoff
        h = np.tanh(0.3 * lab[:, None] @ self.ph + self.noise * rng.normal(size=(w, m.n_robots, 6)))
        active = rng.random((w, m.n_robots)) > 0.3
        active[0] = False  # a window without an active robot
        active[1, 0] = True
        return Pred(z.astype(np.float32), h.astype(np.float32), active, lab.astype(np.float32), m.task)


def ref_run(source, cfg):
    """kind -> metric -> group -> (E_k [K], AUC): the whole per-run protocol, written from the paper."""
    draws = [d.subsets for d in make_draws(source, cfg)]  # the draws themselves are checked below
    pool = {m.index: p for p, m in enumerate(source.episodes(cfg.label_split))}
    weights = ref_log_trapezoid_weights(cfg.budgets)
    out = {}
    for kind, attr in (("z", "z_hat"), ("h", "h")):
        probes = []
        for k in cfg.budgets:
            row = []
            for subsets in draws:
                X, Y = [], []
                for ep in subsets[k]:
                    p = source.predict(cfg.label_split, pool[ep])
                    f = getattr(p, attr)
                    for w in range(f.shape[0]):
                        for i in range(f.shape[1]):
                            if p.active[w, i]:
                                X.append(f[w, i].astype(float))
                                Y.append(p.labels[w].astype(float))
                row.append(ref_ridge(np.array(X), np.array(Y), cfg.ridge_alpha))
            probes.append(row)
        res = {"acc": {}, "agr": {}}
        fam_values = {"acc": [], "agr": []}
        for fam in cfg.families:
            per_episode = {"acc": [], "agr": []}
            for pos, m in enumerate(source.episodes(fam)):
                p = source.predict(fam, pos)
                f = getattr(p, attr).astype(float)
                A = np.zeros((len(cfg.budgets), len(draws), 10))
                G = np.zeros_like(A)
                for ki in range(len(cfg.budgets)):
                    for di in range(len(draws)):
                        yhat = probes[ki][di](f)
                        vals = [ref_window(yhat[w], p.active[w], p.labels[w].astype(float), SCALES)
                                for w in range(f.shape[0])]
                        vals = [v for v in vals if v is not None]
                        A[ki, di] = np.mean([v[0] for v in vals], axis=0)  # window -> episode
                        G[ki, di] = np.mean([v[1] for v in vals], axis=0)
                per_episode["acc"].append((m.task, A))
                per_episode["agr"].append((m.task, G))
            for metric in ("acc", "agr"):
                tasks = sorted({t for t, _ in per_episode[metric]})
                tb = np.mean([np.mean([v for t, v in per_episode[metric] if t == task], axis=0)
                              for task in tasks], axis=0)  # task-balanced [K, Dr, Q]
                fam_values[metric].append(tb)
                e_k = tb.mean(axis=(1, 2))  # mean over draws and the ten quantities
                res[metric][fam] = (e_k, float(weights @ e_k))
        for metric in ("acc", "agr"):
            e_k = np.mean(fam_values[metric], axis=0).mean(axis=(1, 2))
            res[metric]["equal_weighted"] = (e_k, float(weights @ e_k))
        out[kind] = res
    return out


# ---------------------------------------------------------------- tests


def test_auc_weights_are_the_log_budget_span_normalised_trapezoid():
    for cfg in (preset("paper"), preset("smoke"), EvalConfig(budgets=(6, 12, 36)), EvalConfig(budgets=(3, 5, 8, 30))):
        np.testing.assert_allclose(cfg.auc_weights, ref_log_trapezoid_weights(cfg.budgets), atol=1e-12)
    assert EvalConfig().auc_weights == (0.25, 0.5, 0.25)  # exactly: the committed reports' weights


def test_ridge_probe_matches_an_svd_reference_with_large_offsets():
    # Correlated columns, scales e^N(0,2), offsets up to |mean|/std ~ 370 (real Z_hat: <= ~40).
    rng = np.random.default_rng(0)
    mixing, scale, offset = rng.normal(size=(40, 40)), np.exp(rng.normal(0, 2, 40)), rng.normal(0, 50, 40)
    draw = lambda r: (rng.normal(size=(r, 40)) @ mixing * scale + offset).astype(np.float32).astype(float)
    X, Xt = draw(3000), draw(500)  # training rows; fresh rows from the same distribution
    Y = X @ rng.normal(size=(40, 10)) / 50 + rng.normal(size=(3000, 10))
    stats = RidgeStats.zeros(40, 10)
    for part in np.array_split(np.arange(3000), 7):  # streamed, as for episodes
        stats.add(RidgeStats.from_rows(X[part], Y[part]))
    ref = ref_ridge(X, Y, 1e-3)(Xt)
    # One-pass float64 sums lose ~eps (|mean|/std)^2; 1e-6 of the prediction range is plenty here.
    np.testing.assert_allclose(fit_ridge(stats, 1e-3).predict(Xt), ref, rtol=0, atol=1e-6 * np.abs(ref).max())


def test_score_run_and_summary_match_the_independent_reference():
    families = ("id_test", "ring")
    cfg = EvalConfig(families=families, n_draws=2, n_bootstrap=4000)
    rng = np.random.default_rng(5)
    runs, refs = [], {}
    n_seeds = 6
    for seed in range(n_seeds):
        for method in ("cs-jepa", "future-recon"):
            src = UnevenSource(10 * seed + (method == "cs-jepa"), 0.5 + 0.15 * rng.normal(), families)
            runs.append(ScoredRun(f"{method}-{seed}", method, seed, score_run(src, cfg, SCALES)))
            refs[(method, seed)] = ref_run(src, cfg)
    res = summarise_runs(runs, cfg)
    for kind in ("z", "h"):
        for metric in ("acc", "agr"):
            for group in (*families, "equal_weighted"):
                for (method, seed), ref in refs.items():
                    got = res["per_run"][f"{method}-{seed}"][kind][metric][group]
                    e_k, auc = ref[kind][metric][group]
                    np.testing.assert_allclose(got["by_budget"], e_k, rtol=1e-6)
                    assert got["auc"] == pytest.approx(auc, rel=1e-6)
                deltas = np.array([refs[("future-recon", s)][kind][metric][group][1]
                                   - refs[("cs-jepa", s)][kind][metric][group][1] for s in range(n_seeds)])
                eff = res["effects"][kind][metric][group]["auc"]
                assert eff["mean"] == pytest.approx(deltas.mean(), rel=1e-6)
                assert eff["p_value"] == pytest.approx(ref_sign_flip(deltas))
                assert eff["n_favourable"] == int((deltas > 0).sum())
                lo, hi = ref_percentile_bootstrap(deltas)
                width = hi - lo
                assert eff["ci_low"] == pytest.approx(lo, abs=0.1 * width)
                assert eff["ci_high"] == pytest.approx(hi, abs=0.1 * width)
                ref_mean = np.mean([refs[("future-recon", s)][kind][metric][group][1] for s in range(n_seeds)])
                cand_mean = np.mean([refs[("cs-jepa", s)][kind][metric][group][1] for s in range(n_seeds)])
                assert res["relative_auc_reduction_pct"][kind][metric][group] == pytest.approx(
                    100 * (ref_mean - cand_mean) / ref_mean, rel=1e-6)
    for method in ("cs-jepa", "future-recon"):
        curve = res["learning_curves"]["z"]["acc"][method]["equal_weighted"]
        for k, point in enumerate(curve):
            v = [refs[(method, s)]["z"]["acc"]["equal_weighted"][0][k] for s in range(n_seeds)]
            assert point["mean"] == pytest.approx(np.mean(v), rel=1e-6)


@dataclass(frozen=True)
class LabelFree:
    __slots__ = ("index", "task", "n_robots")  # no label attribute can be read
    index: int
    task: str
    n_robots: int


def test_paper_pool_draws_are_stratified_nested_label_free_and_order_independent():
    pool = [LabelFree(i, t, n) for i, (t, n) in enumerate((t, n) for t in TASKS for n in (10, 18) for _ in range(20))]
    draws = draw_label_subsets(pool, (6, 12, 24), 5, 0)
    shuffled = [pool[p] for p in np.random.default_rng(1).permutation(len(pool))]
    assert [d.subsets for d in draw_label_subsets(shuffled, (6, 12, 24), 5, 0)] == [d.subsets for d in draws]
    assert [d.subsets for d in draw_label_subsets(pool, (6, 12, 24), 2, 0)] == [d.subsets for d in draws[:2]]
    stratum = {m.index: (m.task, m.n_robots) for m in pool}
    for d in draws:
        for k, per in ((6, 1), (12, 2), (24, 4)):
            counts = Counter(stratum[i] for i in d.subsets[k])
            assert len(counts) == 6 and set(counts.values()) == {per}
        assert set(d.subsets[6]) <= set(d.subsets[12]) <= set(d.subsets[24])
    assert len({d.subsets[24] for d in draws}) == 5  # five different draws


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 12])
def test_sign_flip_is_exact_and_two_sided(n):
    rng = np.random.default_rng(n)
    for _ in range(3):
        d = rng.normal(0.2, 1.0, n)
        p = sign_flip_p_value(d)
        assert p == pytest.approx(ref_sign_flip(d))
        assert p == sign_flip_p_value(-d)  # two-sided: symmetric in the sign of the effect
    assert sign_flip_p_value(np.full(12, 0.3)) == pytest.approx(2 / 4096)  # the paper's 0.000488
    assert sign_flip_p_value(np.full(8, 0.3)) == pytest.approx(2 / 256)  # the paper's 0.0078125


def test_bootstrap_resamples_paired_seed_deltas():
    rng = np.random.default_rng(0)
    shared = rng.normal(0, 1.0, 10)  # a seed effect common to both methods
    ref, cand = shared + 0.3 + 0.05 * rng.normal(size=10), shared + 0.05 * rng.normal(size=10)
    eff = paired_effect(ref, cand, n_resamples=5000, seed=0)
    assert (eff.ci_low, eff.ci_high) == bootstrap_mean_ci(ref - cand, n_resamples=5000, seed=0)
    lo, hi = ref_percentile_bootstrap(ref - cand)
    assert eff.ci_low == pytest.approx(lo, abs=0.01) and eff.ci_high == pytest.approx(hi, abs=0.01)
    assert eff.ci_high - eff.ci_low < 0.2  # an unpaired resampling would be ~10x wider here


@pytest.mark.parametrize("preset_name", ["paper", "smoke"])
def test_swarm_eval_budgets_override_re_derives_the_auc_weights(preset_name):
    # `--set budgets=...` starts from a preset whose weights were derived for its own budgets.
    from training.cli_eval import build_parser, resolve_config

    cfg = resolve_config(build_parser().parse_args(
        ["--data", "d", "--runs", "r", "--out", "o", "--preset", preset_name, "--set", "budgets=6,12,36"]))
    np.testing.assert_allclose(cfg.auc_weights, ref_log_trapezoid_weights((6, 12, 36)), atol=1e-12)
    assert any(d.startswith("auc_weights =") for d in cfg.protocol_deviations())
    explicit = resolve_config(build_parser().parse_args(
        ["--data", "d", "--runs", "r", "--out", "o", "--preset", preset_name,
         "--set", "budgets=6,12,36", "--set", "auc_weights=0.2,0.3,0.5"]))
    assert explicit.auc_weights == (0.2, 0.3, 0.5)
