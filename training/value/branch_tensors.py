"""What the value study needs from a branch dataset, precomputed once per trained agent.

For every base episode of a split, grouped by swarm size N (C contexts, P plans, S plan steps,
H = |horizons|):
    h            [C, N, 64]         the frozen agent's memory after the context's 16-frame history
    active_t     [C, N]             receivers at the context frame
    alphas       [P, W]             the plans, each flattened to one vector
    target       [C, P, H, 17, D]   Z of the branch future (cs-jepa) or its raw field R (future-recon)
    e_future     [C, P, N, H, 64]   each receiver's own frozen embedding at t + h (the anchor's target)
    active_future[C, P, N, H]
    utility      [C, P]             u(a) of each branch
Everything the agent reads is the base episode's history: plans only change the branch futures.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from agents import Agent, unroll_window
from agents.encoder import LocalEncoder
from physics_server.observation import build_observation
from training.tokenizer import raw_field, tokenize


@dataclass
class SizeGroupTensors:
    """The contexts of every base episode with N robots, stacked (shapes in the module docstring)."""

    n_robots: int
    episode: np.ndarray  # [C] index of the base episode in the split
    context_frame: np.ndarray  # [C]
    task: list[str]  # [C]
    h: torch.Tensor
    active_t: torch.Tensor
    alphas: torch.Tensor
    target: torch.Tensor
    e_future: torch.Tensor
    active_future: torch.Tensor
    utility: torch.Tensor

    @property
    def n_contexts(self) -> int:
        return int(self.h.shape[0])

    @property
    def n_plans(self) -> int:
        return int(self.alphas.shape[0])


def _history(episode, frames: np.ndarray, context: int) -> tuple[torch.Tensor, torch.Tensor]:
    """obs [C, context, N, 10] and adjacency [C, context, N, N] of the windows ending at ``frames``."""
    obs = np.asarray(episode.observations())  # [T, N, 10]
    adjacency = np.asarray(episode.adjacency, dtype=bool)  # [T, N, N]
    index = frames[:, None] - np.arange(context - 1, -1, -1)[None, :]  # [C, context]
    return torch.from_numpy(obs[index]), torch.from_numpy(adjacency[index])  # fancy indexing copies


@torch.no_grad()
def episode_tensors(agent: Agent, target_encoder: LocalEncoder, method: str, item, context: int,
                    horizons: tuple[int, ...]) -> dict[str, torch.Tensor]:
    """The study's tensors of one base episode ``item`` (a BranchEpisode)."""
    branches = item.branches
    frames = np.asarray(branches.context_frames, dtype=np.int64)  # [C]
    obs, adjacency = _history(item.episode, frames, context)
    h = unroll_window(agent, obs, adjacency)  # [C, N, 64]
    active_t = torch.from_numpy(np.array(item.episode.active, dtype=bool)[frames])  # [C, N]
    steps = [k - 1 for k in horizons]  # branch frame t_c + k is step index k - 1
    pos = np.asarray(branches.positions)[:, :, steps]  # [C, P, H, N, 2]
    active_f = np.asarray(branches.active, dtype=bool)[:, :, steps]  # [C, P, H, N]
    obs_f = torch.from_numpy(build_observation(pos, np.asarray(branches.velocities)[:, :, steps],
                                               np.asarray(branches.task_vectors)[:, :, steps], active_f))  # [C, P, H, N, 10]
    active_f_t = torch.from_numpy(active_f)
    pos_t = obs_f[..., 0:2]
    if method == "cs-jepa":
        target = tokenize(target_encoder(obs_f), pos_t, active_f_t)  # [C, P, H, 17, 65]
    else:
        target = raw_field(obs_f[..., 0:6], pos_t, active_f_t)  # [C, P, H, 17, 7]
    return {
        "h": h, "active_t": active_t,
        "target": target,
        "e_future": agent.encoder(obs_f).transpose(2, 3).contiguous(),  # [C, P, N, H, 64]
        "active_future": active_f_t.transpose(2, 3).contiguous(),  # [C, P, N, H]
        "utility": torch.from_numpy(np.array(branches.utility, dtype=np.float64)),  # [C, P]
        "alphas": torch.from_numpy(np.array(branches.alphas, dtype=np.float32).reshape(len(branches.alphas), -1)),  # [P, W]
    }


def split_tensors(agent: Agent, target_encoder: LocalEncoder, method: str, episodes: list, context: int,
                  horizons: tuple[int, ...]) -> dict[int, SizeGroupTensors]:
    """Every base episode of a split, grouped by N (the contexts of one N stacked)."""
    by_size: dict[int, list[tuple[int, object, dict]]] = {}
    for index, item in enumerate(episodes):
        by_size.setdefault(int(item.n_robots), []).append(
            (index, item, episode_tensors(agent, target_encoder, method, item, context, horizons)))
    groups: dict[int, SizeGroupTensors] = {}
    for n, rows in sorted(by_size.items()):
        alphas = rows[0][2]["alphas"]
        if any(not torch.equal(r[2]["alphas"], alphas) for r in rows):
            raise ValueError("the branch dataset's episodes do not share one plan family")
        cat = {key: torch.cat([r[2][key] for r in rows]) for key in
               ("h", "active_t", "target", "e_future", "active_future", "utility")}
        frames = [np.asarray(r[1].branches.context_frames) for r in rows]
        groups[n] = SizeGroupTensors(
            n_robots=n, episode=np.concatenate([np.full(len(f), r[0]) for f, r in zip(frames, rows)]),
            context_frame=np.concatenate(frames), task=[r[1].task for f, r in zip(frames, rows) for _ in f],
            alphas=alphas, **cat)
    return groups
