"""The oracle's view of a dataset: per scored window, the true targets a probe may read.

For the windows ``training.predict.label_windows`` scores (end frame t, label y(t+4), robots active
at t), each episode gives, one row per window:

* ``R``: the true raw field R_{t+4} = ``raw_field`` of observation channels 0..5 at frame t+4 over
  the robots active at t+4 (17 x 7 = 119 floats), the Future-Recon target;
* ``Z``: the true latent Z_{t+4} = ``tokenize(target_encoder(o_{t+4}), pos, active)`` (17 x 65 =
  1105) with the stage-0 checkpoint's target encoder, the CS-JEPA target; the same computation
  as stage 1's targets (``training.stage1``), only with a stage-0 checkpoint;
* ``y_t``: the true current state y(t) (the 10 labels of frame t);

and the labels persistence and the label statistics read. ``OracleFeatureSource`` hands one of
them to the evaluation pipeline as every robot's feature vector (the ``z_hat`` slot; ``h`` is empty),
so the probes' rows, draws, endpoints and task balancing are exactly those of a run's probes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from training.predict import PREDICTED_HORIZON, label_windows
from training.tokenizer import raw_field, tokenize
from training.windows import episode_observations

FEATURES = ("R", "Z", "y_t")


@dataclass(frozen=True)
class OracleWindows:
    """One episode's scored windows (W of them, N robots)."""

    labels: np.ndarray  # [W, Q] y(t+4)
    labels_short: np.ndarray  # [W, Q] y(t + short horizon)
    active: np.ndarray  # [W, N] bool, active at t
    features: dict[str, np.ndarray]  # "R" [W, 119], "Z" [W, 1105] (with stage 0), "y_t" [W, Q]
    changed: np.ndarray  # [Q] frames of the whole episode in which the quantity changed
    steps: int  # T - 1, the frame pairs ``changed`` counted over
    task: str


def load_target_encoder(path: str | Path) -> torch.nn.Module:
    """The frozen target encoder of a stage-0 checkpoint (``CheckpointError`` if it is not one)."""
    from agents.checkpoint import CheckpointError
    from agents.encoder import LocalEncoder
    from training.stage1 import _stage0_agent_config, load_stage0

    stage0 = load_stage0(path)
    state = stage0["state"]["target_encoder"]
    if not all(torch.is_tensor(t) and (not t.is_floating_point() or bool(torch.isfinite(t).all()))
               for t in state.values()):
        raise CheckpointError(f"{path}: the stage-0 target_encoder holds non-tensor or non-finite weights")
    encoder = LocalEncoder(_stage0_agent_config(stage0, path))
    try:
        encoder.load_state_dict(state)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: the stage-0 target encoder does not match its agent config ({exc})") from None
    encoder.requires_grad_(False)
    return encoder.eval()


@torch.no_grad()
def oracle_windows(episode: Any, stride: int, scales: np.ndarray, change_tolerance: float,
                   short_horizon: int, target_encoder: torch.nn.Module | None = None) -> OracleWindows:
    """The ``OracleWindows`` of one episode (module docstring)."""
    scored = label_windows(episode, stride)  # t [W], labels y(t+4), active at t
    future = scored.t + PREDICTED_HORIZON  # [W] frames t+4
    obs = torch.from_numpy(episode_observations(episode))[future]  # [W, N, 10]
    active_future = torch.from_numpy(np.array(episode.active, dtype=bool)[future])  # [W, N]
    pos = obs[..., 0:2]  # [W, N, 2]
    w = len(future)
    features = {"R": raw_field(obs[..., 0:6], pos, active_future).reshape(w, -1).numpy()}  # [W, 119]
    if target_encoder is not None:
        z = tokenize(target_encoder(obs), pos, active_future)  # [W, 17, 65]
        features["Z"] = z.reshape(w, -1).numpy()  # [W, 1105]
    labels_all = np.asarray(episode.labels, dtype=np.float64)  # [T, Q]
    features["y_t"] = labels_all[scored.t].astype(np.float32)  # [W, Q]
    steps = np.abs(np.diff(labels_all, axis=0))  # [T-1, Q]
    changed = (steps > change_tolerance * np.asarray(scales, dtype=np.float64)).sum(axis=0)  # [Q]
    return OracleWindows(labels=np.asarray(scored.labels, dtype=np.float64),
                         labels_short=labels_all[scored.t + short_horizon], active=scored.active,
                         features=features, changed=changed, steps=int(steps.shape[0]), task=scored.task)


class OracleTable:
    """The ``OracleWindows`` of a dataset's episodes, each computed once and kept (a few hundred MB
    with Z for the paper dataset: one row per window, not per robot)."""

    def __init__(self, dataset: Any, load: Callable[[Any], OracleWindows]):
        self.dataset, self.load = dataset, load
        self._splits: dict[str, Any] = {}
        self._windows: dict[tuple[str, int], OracleWindows] = {}

    def episodes(self, split: str) -> Sequence[Any]:
        """Metadata of ``split`` (index, task, n_robots)."""
        if split not in self._splits:
            self._splits[split] = self.dataset.split(split)
        return self._splits[split].episodes

    def windows(self, split: str, position: int) -> OracleWindows:
        """The windows of the episode at ``position`` of ``split``."""
        key = (split, int(position))
        if key not in self._windows:
            self.episodes(split)
            self._windows[key] = self.load(self._splits[split].load(int(position)))
        return self._windows[key]


@dataclass(frozen=True)
class _RobotFeatures:
    """``WindowPredictionsLike`` of one episode: the oracle feature as every robot's ``z_hat``."""

    z_hat: np.ndarray  # [W, N, D] (a broadcast view)
    h: np.ndarray  # [W, N, 0]
    active: np.ndarray  # [W, N]
    labels: np.ndarray  # [W, Q]
    task: str


class OracleFeatureSource:
    """``PredictionSource`` whose every robot's features are the oracle feature ``name`` of its window."""

    def __init__(self, table: Any, name: str):
        self.table, self.name = table, name

    def episodes(self, split: str) -> Sequence[Any]:
        return self.table.episodes(split)

    def predict(self, split: str, position: int) -> _RobotFeatures:
        win = self.table.windows(split, position)
        w, n = win.active.shape
        feats = win.features[self.name]  # [W, D]
        return _RobotFeatures(z_hat=np.broadcast_to(feats[:, None, :], (w, n, feats.shape[-1])),
                              h=np.zeros((w, n, 0), dtype=np.float32), active=win.active,
                              labels=win.labels, task=win.task)
