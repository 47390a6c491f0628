"""Mass recovery: how well a linear map reads the token mass column of the true Z from the
tokens' embedding part (a stage-0 criterion figure; labels are never read).

On model-selection frames, Z = tokenize(target_encoder(o_t), pos, active) is [17, 65]: per token
64 embedding means and one mass. A ridge map from the 17 x 64 embedding part (standardised with
the fit half's mean and std, intercept unpenalised, penalty ``alpha``) to the 17 masses is fitted
on the frames of every other selection episode (episodes enumerated by swarm size, then index;
even ones fit, odd ones score) and scored on the rest:
``mass_recovery_r2 = 1 - SSE / SST`` pooled over the 17 masses (the global token's mass is constant
and adds nothing to either sum). ``mass_variance_share`` is the mass column's share of the summed
per-entry variance of Z over the sampled frames; ``mass_variance_share_standardised`` the same once
every non-constant entry is scaled to unit variance, as a standardising probe sees Z.
Frames are a seeded sample, so the figure is cheap and repeatable.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from training.eval.probes import RidgeStats, fit_ridge
from training.tokenizer import N_TOKENS, tokenize
from training.windows import WindowSet

FRAMES_PER_HALF = 1500  # sampled frames on each side of the fit / score split
RIDGE_ALPHA = 10.0  # on standardised features: small against FRAMES_PER_HALF (R^2 is flat in 1..1000)
SAMPLE_SEED = 0


def _half_frames(windows: WindowSet, frames: int, rng: np.random.Generator) -> list[list[tuple[int, np.ndarray, np.ndarray]]]:
    """Per half: [(n_robots, episode ids [F_n], frame ids [F_n])], at most ``frames`` frames each."""
    episodes = [(n, e) for n in sorted(windows.groups) for e in range(windows.groups[n].arrays["obs"].shape[0])]
    halves = []
    for parity in (0, 1):
        mine = episodes[parity::2]
        rows = [(n, e, t) for n, e in mine for t in range(windows.groups[n].arrays["obs"].shape[1])]
        pick = np.sort(rng.choice(len(rows), size=min(frames, len(rows)), replace=False)) if rows else []
        chosen = np.asarray([rows[i] for i in pick], dtype=np.int64).reshape(-1, 3)  # [F, 3]
        halves.append([(int(n), chosen[chosen[:, 0] == n, 1], chosen[chosen[:, 0] == n, 2])
                       for n in np.unique(chosen[:, 0])])
    return halves


@torch.no_grad()
def selection_tokens(encoder: nn.Module, windows: WindowSet, frames: int = FRAMES_PER_HALF,
                     seed: int = SAMPLE_SEED) -> tuple[torch.Tensor, torch.Tensor]:
    """Z of sampled frames of the fit and the score half: ([F_fit, 17, 65], [F_score, 17, 65])."""
    rng = np.random.default_rng(seed)
    out = []
    for half in _half_frames(windows, frames, rng):
        parts = [torch.zeros(0, N_TOKENS, 1)]  # an empty half (fewer than two episodes)
        for n, episode, frame in half:
            group = windows.groups[n]
            obs = group.arrays["obs"][episode, frame]  # [F_n, N, 10]
            active = group.arrays["active"][episode, frame]  # [F_n, N]
            parts.append(tokenize(encoder(obs), obs[..., 0:2], active))  # [F_n, 17, 65]
        out.append(torch.cat(parts[1:]) if len(parts) > 1 else parts[0])
    return out[0], out[1]


def _ridge_r2(x_fit: np.ndarray, y_fit: np.ndarray, x_score: np.ndarray, y_score: np.ndarray,
              alpha: float) -> float | None:
    """Pooled R^2 on the score half of the evaluation's ridge probe (``training.eval.probes``:
    standardised features, unpenalised intercept) fitted on the fit half (None if undefined)."""
    if len(x_fit) < 2 or len(x_score) < 2:
        return None
    probe = fit_ridge(RidgeStats.from_rows(x_fit, y_fit), alpha)
    residual = y_score - probe.predict(x_score)  # [S, K]
    total = ((y_score - y_score.mean(axis=0)) ** 2).sum()
    return float(1.0 - (residual ** 2).sum() / total) if total > 0 else None


def mass_figures(z_fit: torch.Tensor, z_score: torch.Tensor, alpha: float = RIDGE_ALPHA) -> dict[str, float | None]:
    """Mass recovery R^2 and the mass column's variance shares (see the module docstring)."""
    fit, score = z_fit.to(torch.float64).numpy(), z_score.to(torch.float64).numpy()  # [F, 17, 65]
    r2 = None
    if len(fit) and len(score):
        latent = fit.shape[-1] - 1
        r2 = _ridge_r2(fit[..., :latent].reshape(len(fit), -1), fit[..., latent],
                       score[..., :latent].reshape(len(score), -1), score[..., latent], alpha)
    both = np.concatenate([z for z in (fit, score) if len(z)] or [fit])  # [F, 17, 65]
    if len(both) < 2:
        return {"mass_recovery_r2": r2, "mass_variance_share": None, "mass_variance_share_standardised": None}
    latent = both.shape[-1] - 1
    var = both.var(axis=0)  # [17, 65]
    varying = var > 0
    return {"mass_recovery_r2": r2,
            "mass_variance_share": float(var[:, latent].sum() / var.sum()) if var.sum() > 0 else None,
            "mass_variance_share_standardised": float(varying[:, latent].sum() / max(1, varying.sum()))}


def mass_record(encoder: nn.Module, windows: WindowSet) -> dict[str, float | None]:
    """``mass_figures`` of ``encoder``'s Z on the sampled frames of ``windows``."""
    return mass_figures(*selection_tokens(encoder, windows))


__all__ = ["FRAMES_PER_HALF", "RIDGE_ALPHA", "SAMPLE_SEED", "selection_tokens", "mass_figures", "mass_record"]
