"""Per-window receiver predictions of a trained agent — the only thing evaluation reads.

``predict_episode`` encodes every frame of an episode once, gathers all windows ending at
``t = 15 .. T-1-4`` (every ``stride``-th) and unrolls them together through the fused training
unroll (``agents.unroll.unroll_window_embedded``), in chunks sized so that even N = 108 stays
within a few tens of MB. Each window starts its GRU from zero at frame t-15 (docs/contracts.md).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agents import Agent, unroll_window_embedded
from training.vector_math import warm_up_vector_math
from training.windows import EpisodeLike, episode_observations, row_normalised_adjacency, window_end_frames

CONTEXT_FRAMES = 16  # frames per window (paper)
PREDICTED_HORIZON = 4  # evaluation reads the t+4 prediction
_CHUNK_ELEMENTS = 4_000_000  # windows per chunk ~ this / (context * N * N): bounds adjacency memory


@dataclass(frozen=True)
class WindowPredictions:
    """Predictions of every robot in every window of one episode (numpy float32)."""

    t: np.ndarray  # [W] int64, window end frame
    z_hat: np.ndarray  # [W, N, 1105] flattened t+4 prediction
    h: np.ndarray  # [W, N, 64] memory at t
    active: np.ndarray  # [W, N] bool, active at t
    labels: np.ndarray  # [W, 10] collective state at t+4
    task: str
    n_robots: int


@torch.no_grad()
def predict_episode(agent: Agent, episode: EpisodeLike, stride: int = 1) -> WindowPredictions:
    """Run ``agent`` on every ``stride``-th window of ``episode``; see ``WindowPredictions``."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    horizons = tuple(agent.cfg.horizons)
    if PREDICTED_HORIZON not in horizons:
        raise ValueError(f"agent predicts horizons {horizons}; evaluation needs t+{PREDICTED_HORIZON}")
    slot = horizons.index(PREDICTED_HORIZON)
    warm_up_vector_math()  # before the first multi-threaded op: repeatable predictions
    was_training = agent.training
    agent.eval()
    obs = torch.from_numpy(episode_observations(episode))  # [T, N, 10]
    n_frames, n_robots = int(obs.shape[0]), int(obs.shape[1])
    e = agent.encode(obs)  # [T, N, 64]
    active = torch.from_numpy(np.array(episode.active, dtype=bool))  # [T, N]
    norm_adj = torch.from_numpy(row_normalised_adjacency(episode.adjacency))  # [T, N, N]
    ends = scored_window_ends(n_frames, stride, max(horizons))  # [W]
    offsets = np.arange(-CONTEXT_FRAMES + 1, 1, dtype=np.int64)  # [16]
    chunk = max(1, _CHUNK_ELEMENTS // (CONTEXT_FRAMES * n_robots * max(n_robots, 8)))
    z_parts, h_parts = [], []
    for start in range(0, len(ends), chunk):
        frames = torch.from_numpy(ends[start : start + chunk, None] + offsets[None, :])  # [B, 16]
        h_last = unroll_window_embedded(agent, e[frames], active[frames], norm_adj[frames])  # [B, N, 64]
        z = agent.predict_collective(h_last)[..., slot, :, :]  # [B, N, 17, 65]
        z_parts.append(z.reshape(z.shape[0], n_robots, -1))  # [B, N, 1105]
        h_parts.append(h_last)
    agent.train(was_training)
    empty = (0, n_robots)
    z_hat = torch.cat(z_parts).numpy() if z_parts else np.zeros(empty + (agent.cfg.target_dim,), np.float32)
    h = torch.cat(h_parts).numpy() if h_parts else np.zeros(empty + (agent.cfg.memory,), np.float32)
    return _window_predictions(episode, ends, z_hat, h)


def label_windows(episode: EpisodeLike, stride: int = 1, max_horizon: int = PREDICTED_HORIZON) -> WindowPredictions:
    """The windows ``predict_episode`` would score (an agent predicting up to ``max_horizon``), with
    their labels and active robots but no features (``z_hat`` and ``h`` are ``[W, N, 0]``): what the
    constant probe reads. No model is run."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    ends = scored_window_ends(int(np.shape(episode.active)[0]), stride, max_horizon)  # [W]
    n_robots = int(np.shape(episode.active)[1])
    empty = np.zeros((len(ends), n_robots, 0), dtype=np.float32)  # [W, N, 0]
    return _window_predictions(episode, ends, empty, empty)


def scored_window_ends(n_frames: int, stride: int, max_horizon: int) -> np.ndarray:
    """End frames t of the windows evaluation scores: t = 15 .. T-1-max_horizon, every
    ``stride``-th (``[W]`` int64). Their labels are those of frame t+4."""
    if max_horizon < PREDICTED_HORIZON:
        raise ValueError(f"max_horizon {max_horizon} < the scored horizon t+{PREDICTED_HORIZON}")
    return window_end_frames(n_frames, CONTEXT_FRAMES, max_horizon)[::stride]


def _window_predictions(episode: EpisodeLike, ends: np.ndarray, z_hat: np.ndarray, h: np.ndarray) -> WindowPredictions:
    """``WindowPredictions`` of the windows ending at ``ends [W]``: labels of t+4, robots active at t."""
    labels = np.asarray(episode.labels, dtype=np.float32)[ends + PREDICTED_HORIZON]  # [W, 10]
    meta = getattr(episode, "meta", None)
    task = str(getattr(meta, "task", getattr(episode, "task", "")))
    return WindowPredictions(
        t=ends.astype(np.int64),
        z_hat=np.ascontiguousarray(z_hat, dtype=np.float32),
        h=np.ascontiguousarray(h, dtype=np.float32),
        active=np.asarray(episode.active, dtype=bool)[ends],
        labels=labels,
        task=task,
        n_robots=int(np.shape(episode.active)[1]),
    )


def load_run_agent(run_dir: str | os.PathLike) -> Agent:
    """The deployed agent of a stage-1 run (``RUN/deploy.pt``); ``CheckpointError`` if unusable."""
    return Agent.load(Path(run_dir) / "deploy.pt")


__all__ = ["WindowPredictions", "predict_episode", "label_windows", "scored_window_ends", "load_run_agent",
           "CONTEXT_FRAMES"]
