"""Endpoints (paper equation 8), their reductions, and per-run scoring on synthetic predictions."""

from dataclasses import dataclass

import numpy as np
import pytest

from training.eval.endpoints import budget_auc, episode_endpoints, task_balanced_mean, window_endpoints
from training.eval.pipeline import EvalConfig, score_run


def test_window_endpoints_by_hand_with_an_inactive_robot():
    scales = np.array([2.0, 1.0])
    labels = np.array([[1.0, 0.0]])  # [W=1, Q=2]
    decoded = np.array([[[3.0, 1.0], [1.0, -1.0], [99.0, 99.0]]])  # [1, N=3, 2]; robot 2 inactive
    active = np.array([[True, True, False]])
    acc, agr, valid = window_endpoints(decoded, active, labels, scales)
    # acc_d = mean_i ((yhat - y)/s)^2: d0: ((2/2)^2 + 0) / 2 = 0.5; d1: (1 + 1) / 2 = 1
    np.testing.assert_allclose(acc, [[0.5, 1.0]])
    # centroid (2, 0); agr_d = mean_i (yhat - c)^2: d0: (1 + 1)/2 = 1; d1: (1 + 1)/2 = 1 (unscaled)
    np.testing.assert_allclose(agr, [[1.0, 1.0]])
    assert valid.tolist() == [True]
    # E_acc and E_agr of eq. (8) are the means over the quantities.
    assert acc.mean() == pytest.approx(0.75) and agr.mean() == pytest.approx(1.0)


def test_episode_mean_skips_empty_windows_and_extra_probe_axes_broadcast():
    rng = np.random.default_rng(0)
    decoded = rng.normal(size=(4, 5, 3, 2, 10))  # [W, N, K, Dr, Q]
    active = rng.random((4, 5)) > 0.3
    active[2] = False  # no active robot: the window is skipped
    labels = rng.normal(size=(4, 10))
    acc, agr = episode_endpoints(decoded, active, labels, np.ones(10))
    assert acc.shape == (3, 2, 10)
    # Same as scoring each probe separately.
    a1, g1 = episode_endpoints(decoded[:, :, 1, 0], active, labels, np.ones(10))
    np.testing.assert_allclose(acc[1, 0], a1)
    np.testing.assert_allclose(agr[1, 0], g1)
    keep = [0, 1, 3]
    ref = [(((decoded[w, active[w], 1, 0] - labels[w]) ** 2).mean(axis=0)) for w in keep]
    np.testing.assert_allclose(a1, np.mean(ref, axis=0))
    with pytest.raises(ValueError):
        episode_endpoints(decoded, np.zeros((4, 5), bool), labels, np.ones(10))


def test_task_balance_and_auc():
    values = np.array([1.0, 3.0, 10.0])  # two flocking episodes, one coverage
    assert task_balanced_mean(values, ["flocking", "flocking", "coverage"]) == pytest.approx((2.0 + 10.0) / 2)
    assert budget_auc(np.array([4.0, 2.0, 1.0])) == pytest.approx(0.25 * 4 + 0.5 * 2 + 0.25 * 1)
    with pytest.raises(ValueError):
        budget_auc(np.array([1.0, 2.0]))


@dataclass(frozen=True)
class Meta:
    index: int
    task: str
    n_robots: int


@dataclass
class Pred:
    z_hat: np.ndarray
    h: np.ndarray
    active: np.ndarray
    labels: np.ndarray
    task: str


class SyntheticSource:
    """Predictions whose features are a linear image of the label plus per-robot noise."""

    def __init__(self, noise: float, seed: int, families, n_windows=12, dz=24, constant=False):
        tasks = ("flocking", "formation", "coverage")
        self.meta = {"train": [Meta(i, tasks[i % 3], (10, 18)[(i // 3) % 2]) for i in range(24)]}
        for f in families:
            self.meta[f] = [Meta(i, tasks[i % 3], 12) for i in range(6)]
        self.noise, self.seed, self.n_windows, self.constant = noise, seed, n_windows, constant
        mix = np.random.default_rng(1000)
        self.proj_z, self.proj_h = mix.normal(size=(10, dz)), mix.normal(size=(10, 8))
        self.loaded: list[tuple[str, int]] = []

    def episodes(self, split):
        return self.meta[split]

    def predict(self, split, position):
        self.loaded.append((split, position))
        m = self.meta[split][position]
        rng = np.random.default_rng([self.seed, position, len(split)])
        labels = rng.normal(size=(self.n_windows, 10))  # [W, 10]
        z = labels[:, None] @ self.proj_z + self.noise * rng.normal(size=(self.n_windows, m.n_robots, 24))
        h = labels[:, None] @ self.proj_h + self.noise * rng.normal(size=(self.n_windows, m.n_robots, 8))
        if self.constant:  # every robot of a window has the same features -> identical predictions
            z, h = np.repeat(z[:, :1], m.n_robots, 1), np.repeat(h[:, :1], m.n_robots, 1)
        active = rng.random((self.n_windows, m.n_robots)) > 0.2
        return Pred(z.astype(np.float32), h.astype(np.float32), active, labels.astype(np.float32), m.task)


def test_score_run_shapes_exact_recovery_and_zero_dispersion():
    cfg = EvalConfig(families=("id_test", "ring"), n_draws=2)
    clean = score_run(SyntheticSource(0.0, 0, cfg.families, constant=True), cfg, np.ones(10))
    assert clean.acc["ring"].shape == (6, 2, 3, 2, 10)  # [E, kinds, budgets, draws, Q]
    assert clean.tasks["ring"] == ["flocking", "formation", "coverage"] * 2
    assert clean.acc["ring"][:, 0].max() < 1e-6  # noise-free linear features: exact decoding
    assert clean.agr["ring"].max() < 1e-12  # identical robot features: no dispersion
    noisy_source = SyntheticSource(1.0, 0, cfg.families)
    noisy = score_run(noisy_source, cfg, np.ones(10))
    assert noisy.acc["id_test"].mean() > 1e-3 and noisy.agr["id_test"].mean() > 1e-3
    # Larger budgets fit better on average (more rows for the same probe).
    per_budget = noisy.acc["id_test"][:, 0].mean(axis=(0, 2, 3))  # [K]
    assert per_budget[2] < per_budget[0]
    # Each label-pool episode is predicted once, only if some draw uses it.
    train_loads = [p for s, p in noisy_source.loaded if s == "train"]
    assert len(train_loads) == len(set(train_loads)) <= 24


def test_scaled_label_variance_is_the_variance_in_scale_units():
    from training.eval.endpoints import scaled_label_variance

    labels = np.array([[0.0, 1.0], [0.5, 3.0], [1.0, 5.0]])  # variances 1/6 and 8/3
    np.testing.assert_allclose(scaled_label_variance(labels, np.array([0.5, 2.0])), [(1 / 6) / 0.25, (8 / 3) / 4])
    with pytest.raises(ValueError, match="W > 0"):
        scaled_label_variance(np.zeros((0, 2)), np.ones(2))


def test_label_variance_weights_give_the_endpoints_of_standardised_quantities():
    """Fixed-scale endpoints times the weights equal the endpoints of predictions and labels that
    are divided by each quantity's label standard deviation (E_acc and E_agr alike)."""
    from training.eval.endpoints import label_variance_weights, scaled_label_variance, window_endpoints

    rng = np.random.default_rng(3)
    w, n, q = 40, 5, 4
    labels = rng.normal(0.0, [0.5, 2.0, 0.1, 1.0], (w, q))  # [W, Q]
    decoded = labels[:, None, :] + rng.normal(0.0, 0.3, (w, n, q))  # [W, N, Q]
    active = rng.random((w, n)) > 0.2
    scales = np.array([1.0, 0.25, 0.1, 0.5])
    weights = label_variance_weights(scaled_label_variance(labels, scales), scales)
    acc, agr, valid = window_endpoints(decoded, active, labels, scales)
    std = labels.std(axis=0)
    acc_std, agr_std, _ = window_endpoints(decoded / std, active, labels / std, np.ones(q))
    np.testing.assert_allclose((acc * weights["acc"])[valid], acc_std[valid], rtol=1e-10)
    np.testing.assert_allclose((agr * weights["agr"])[valid], agr_std[valid], rtol=1e-10)
    flat = labels.copy()
    flat[:, 2] = 0.7
    with pytest.raises(ValueError, match="no label variance for c"):
        label_variance_weights(scaled_label_variance(flat, scales), scales, ["a", "b", "c", "d"])
