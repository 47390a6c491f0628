"""Random Fourier probe features: kernel approximation, seeding, and a probe that reads what a
linear one cannot; config, cache key and protocol-deviation bookkeeping."""

from __future__ import annotations

import numpy as np
import pytest

from training.eval.feature_maps import RandomFourierFitter, fit_random_fourier
from training.eval.pipeline import EvalConfig, EvalConfigError, score_run
from training.eval.score_cache import cache_key
from test_eval_endpoints import Meta, Pred  # the episode metadata / prediction stand-ins

SCALES = np.ones(10)  # the fixed quantity scales s_d enter the cache key


def _blocks(seed: int, n_blocks: int = 6, rows: int = 300, dim: int = 5) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    scale = np.array([1.0, 10.0, 0.1, 3.0, 1.0])[:dim]
    return [rng.normal(size=(rows, dim)) * scale + 7.0 for _ in range(n_blocks)]


def test_features_approximate_the_rbf_kernel_of_standardised_rows():
    blocks = _blocks(0)
    fmap = fit_random_fourier(blocks, n_features=20000, seed=1)
    rows = np.concatenate(blocks)
    standard = (rows - rows.mean(0)) / rows.std(0)
    x, y = rows[:40], rows[40:80]
    approx = (fmap(x) * fmap(y)).sum(-1)  # [40]
    exact = np.exp(-np.square(standard[:40] - standard[40:80]).sum(-1) / (2 * fmap.bandwidth ** 2))
    assert np.abs(approx - exact).max() < 0.05
    # median heuristic: sigma^2 = median squared distance / 2, about the dimension for standard rows
    assert 0.6 * 5 < fmap.bandwidth ** 2 < 1.4 * 5
    assert fmap(rows[:3]).dtype == np.float32 and fmap(rows[:3]).shape == (3, 20000)


def test_same_seed_same_map_other_seed_other_map_and_bad_input_is_refused():
    a = fit_random_fourier(_blocks(0), 64, seed=3)
    b = fit_random_fourier(_blocks(0), 64, seed=3)
    c = fit_random_fourier(_blocks(0), 64, seed=4)
    x = _blocks(9)[0][:5]
    np.testing.assert_array_equal(a(x), b(x))
    assert not np.allclose(a(x), c(x))
    with pytest.raises(ValueError, match="n_features"):
        RandomFourierFitter(0, seed=0)
    with pytest.raises(ValueError, match="two feature rows"):
        fit_random_fourier([np.zeros((1, 5))], 8, seed=0)


class SquareSource:
    """Robots see u; the collective labels are u squared (a linear probe cannot decode them)."""

    def __init__(self, families):
        self.meta = {"train": [Meta(i, "flocking", 8) for i in range(24)]}
        for f in families:
            self.meta[f] = [Meta(i, "flocking", 8) for i in range(4)]

    def episodes(self, split):
        return self.meta[split]

    def predict(self, split, position):
        rng = np.random.default_rng([position, len(split)])
        u = rng.uniform(-2, 2, size=(30, 3))  # [W, 3] the window's latent state
        labels = np.square(u[:, np.arange(10) % 3])  # [W, 10]
        z = np.repeat(u[:, None], 8, axis=1)  # [W, N, 3]: every robot sees u
        return Pred(z.astype(np.float32), z.astype(np.float32), np.ones((30, 8), dtype=bool),
                    labels.astype(np.float32), "flocking")


def test_random_fourier_probe_decodes_a_nonlinear_label_the_linear_probe_cannot():
    families = ("id_test",)
    linear = EvalConfig(families=families, n_draws=2, ridge_alpha=1.0)
    fourier = EvalConfig(families=families, n_draws=2, ridge_alpha=1.0, probe_features="random_fourier",
                         fourier_features=256)
    lin = score_run(SquareSource(families), linear, np.ones(10)).acc["id_test"]  # [E, F, K, Dr, Q]
    rff = score_run(SquareSource(families), fourier, np.ones(10)).acc["id_test"]
    assert rff[:, 0, -1].mean() < 0.1 * lin[:, 0, -1].mean()  # z probe, largest budget
    assert rff[:, 1, -1].mean() < 0.1 * lin[:, 1, -1].mean()  # h probe
    again = score_run(SquareSource(families), fourier, np.ones(10)).acc["id_test"]
    np.testing.assert_array_equal(rff, again)  # seeded: the same scores


def test_probe_feature_settings_are_checked_keyed_and_reported():
    with pytest.raises(EvalConfigError, match="probe_features"):
        EvalConfig(probe_features="mlp")
    with pytest.raises(EvalConfigError, match="fourier_features"):
        EvalConfig(probe_features="random_fourier", fourier_features=0)
    key = cache_key("a" * 64, "b" * 64, EvalConfig(), SCALES)
    # linear: the Fourier fields do nothing and leave the key (and the deviations) alone
    assert cache_key("a" * 64, "b" * 64, EvalConfig(fourier_seed=5, fourier_features=9), SCALES) == key
    assert EvalConfig(fourier_seed=5).protocol_deviations() == []
    fourier = EvalConfig(probe_features="random_fourier")
    assert cache_key("a" * 64, "b" * 64, fourier, SCALES) != key
    assert cache_key("a" * 64, "b" * 64, EvalConfig(probe_features="random_fourier", fourier_seed=1), SCALES) != \
        cache_key("a" * 64, "b" * 64, fourier, SCALES)
    assert fourier.protocol_deviations() == ["probe_features = random_fourier (paper: linear)"]
    assert EvalConfig.from_dict(fourier.to_dict()) == fourier
