"""Window indexing, epoch batch order, and per-episode precomputed tensors for training.

A window ends at frame t with ``context-1 <= t <= T-1-max(horizons)`` and uses frames
``t-context+1 .. t`` (181 windows in a 200-frame episode for the paper's 16 frames and t+4).

Frozen parts (encoder outputs, targets, normalised adjacency) are computed once per *episode*, not
per window: windows are overlapping slices of an episode's frames, so storing ``[E, T, ...]`` per
swarm size and gathering ``(episode, t)`` slices keeps memory at one copy of every frame. Batches
never mix swarm sizes (tensors stay dense without padding): each epoch permutes the windows of
every size group with a generator seeded by (seed, epoch) only, cuts each group into batches, and
shuffles the batch order with the same generator. Every window is visited once per epoch; the last
batch of a group may be smaller. Paired methods therefore see exactly the same window order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable, Iterator, Protocol

import numpy as np
import torch


def window_end_frames(n_frames: int, context: int = 16, max_horizon: int = 4) -> np.ndarray:
    """Frames t that can end a window: ``context-1 <= t <= n_frames-1-max_horizon``."""
    first, last = context - 1, n_frames - 1 - max_horizon
    if last < first:
        return np.zeros(0, dtype=np.int64)
    return np.arange(first, last + 1, dtype=np.int64)  # [W]


class EpisodeLike(Protocol):
    """The fields of ``training.data`` episodes that training reads (never ``labels``)."""

    positions: np.ndarray  # [T, N, 2]
    velocities: np.ndarray  # [T, N, 2]
    task_vectors: np.ndarray  # [T, N, 2]
    active: np.ndarray  # [T, N] bool
    adjacency: np.ndarray  # [T, N, N] bool


def episode_observations(episode: EpisodeLike) -> np.ndarray:
    """Per-robot observations ``[T, N, 10]`` of an episode, via the physics-server contract."""
    from physics_server.observation import build_observation

    obs = build_observation(episode.positions, episode.velocities, episode.task_vectors, episode.active)
    return np.array(obs, dtype=np.float32)  # [T, N, 10], a writable copy (episodes are memory-mapped)


def row_normalised_adjacency(adjacency: np.ndarray) -> np.ndarray:
    """Bool adjacency ``[..., N, N]`` -> float32 rows summing to 1 (all-zero rows stay zero).

    ``A_norm @ h`` is then the masked neighbour mean of the contract (zero with no neighbour).
    """
    adj = np.asarray(adjacency, dtype=np.float32)  # [..., N, N]
    degree = adj.sum(axis=-1, keepdims=True)  # [..., N, 1]
    return adj / np.maximum(degree, 1.0)


@dataclass
class SizeGroup:
    """Per-frame arrays of all episodes of one swarm size, stacked ``[E, T, ...]``."""

    n_robots: int
    arrays: dict[str, torch.Tensor]  # name -> [E, T, ...]
    window_episode: np.ndarray  # [W] index of the episode inside the group
    window_end: np.ndarray  # [W] end frame t of each window

    @property
    def n_windows(self) -> int:
        return int(self.window_end.shape[0])

    def _gather(self, name: str, episode: np.ndarray, frames: np.ndarray) -> torch.Tensor:
        """Rows ``(episode[b], frames[b, k])`` of ``name`` -> ``[B, K, ...]``: one index_select of
        whole contiguous frames through a flat (episode * T + frame) index."""
        array = self.arrays[name]  # [E, T, ...]
        flat = torch.from_numpy((episode[:, None] * array.shape[1] + frames).reshape(-1).astype(np.int64))  # [B * K]
        rows = array.flatten(0, 1).index_select(0, flat)  # [B * K, ...]
        return rows.view(*frames.shape, *array.shape[2:])

    def context(self, name: str, episode: np.ndarray, end: np.ndarray, length: int) -> torch.Tensor:
        """Context frames ``end-length+1 .. end`` of ``name``: ``[B, length, ...]``."""
        offsets = np.arange(-length + 1, 1, dtype=np.int64)  # [L]
        return self._gather(name, episode, end[:, None] + offsets[None, :])  # [B, L, ...]

    def future(self, name: str, episode: np.ndarray, end: np.ndarray, horizons: Iterable[int]) -> torch.Tensor:
        """Frames ``end + h`` for every horizon: ``[B, H, ...]``."""
        offsets = np.asarray(list(horizons), dtype=np.int64)  # [H]
        return self._gather(name, episode, end[:, None] + offsets[None, :])  # [B, H, ...]


@dataclass
class WindowSet:
    """All windows of one split, grouped by swarm size."""

    groups: dict[int, SizeGroup]  # n_robots -> group
    context_frames: int
    horizons: tuple[int, ...]

    @property
    def n_windows(self) -> int:
        return sum(g.n_windows for g in self.groups.values())

    def batches(self, batch_size: int, seed: int, epoch: int) -> list[tuple[int, np.ndarray]]:
        """The epoch's batches as ``(n_robots, window ids)``; see :func:`epoch_batches`."""
        sizes = {n: g.n_windows for n, g in self.groups.items()}
        return epoch_batches(sizes, batch_size, seed, epoch)

    def ordered_batches(self, batch_size: int) -> list[tuple[int, np.ndarray]]:
        """Unshuffled batches (evaluation): every window once, in storage order."""
        out: list[tuple[int, np.ndarray]] = []
        for n in sorted(self.groups):
            ids = np.arange(self.groups[n].n_windows, dtype=np.int64)
            out.extend((n, ids[i : i + batch_size]) for i in range(0, len(ids), batch_size))
        return out


def epoch_batches(
    windows_per_size: dict[int, int], batch_size: int, seed: int, epoch: int
) -> list[tuple[int, np.ndarray]]:
    """Shuffled, size-homogeneous batches covering every window exactly once.

    The generator is seeded by ``(seed, epoch)`` only — never by the method — so paired runs see
    identical batches, and a resumed run can rebuild any epoch's order without stored state.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch)]))
    batches: list[tuple[int, np.ndarray]] = []
    for n in sorted(windows_per_size):
        perm = rng.permutation(windows_per_size[n]).astype(np.int64)  # [W_n]
        batches.extend((n, perm[i : i + batch_size]) for i in range(0, len(perm), batch_size))
    order = rng.permutation(len(batches))
    return [batches[i] for i in order]


PerEpisodeFn = Callable[[EpisodeLike, np.ndarray], dict[str, np.ndarray]]


def build_window_set(
    episodes: Iterator[EpisodeLike] | Iterable[EpisodeLike],
    per_episode: PerEpisodeFn,
    context_frames: int,
    horizons: tuple[int, ...],
) -> WindowSet:
    """Compute ``per_episode(episode, obs)`` once for every episode and index its windows.

    ``per_episode`` returns per-frame arrays ``name -> [T, ...]`` (e.g. frozen embeddings, targets);
    ``obs`` (``[T, N, 10]``) is passed so callers need not rebuild it. Always stored as well:
    ``active`` ``[T, N]`` bool and ``adjacency`` ``[T, N, N]`` row-normalised float32.
    """
    stacks: dict[int, dict[str, list[np.ndarray]]] = {}
    ends: dict[int, list[tuple[int, np.ndarray]]] = {}
    for episode in episodes:
        obs = episode_observations(episode)  # [T, N, 10]
        n_frames, n_robots = obs.shape[0], obs.shape[1]
        arrays = {
            "active": np.asarray(episode.active, dtype=bool),  # [T, N]
            "adjacency": row_normalised_adjacency(episode.adjacency),  # [T, N, N]
        }
        arrays.update(per_episode(episode, obs))
        group = stacks.setdefault(n_robots, {})
        for name, value in arrays.items():
            group.setdefault(name, []).append(np.asarray(value))
        index = len(ends.setdefault(n_robots, []))
        ends[n_robots].append((index, window_end_frames(n_frames, context_frames, max(horizons))))
    groups: dict[int, SizeGroup] = {}
    for n_robots, named in stacks.items():
        tensors = {name: torch.from_numpy(np.stack(values)) for name, values in named.items()}  # [E, T, ...]
        episode_ids = np.concatenate([np.full(len(t), i, dtype=np.int64) for i, t in ends[n_robots]])  # [W]
        end_frames = np.concatenate([t for _, t in ends[n_robots]])  # [W]
        groups[n_robots] = SizeGroup(n_robots, tensors, episode_ids, end_frames)
    return WindowSet(groups, context_frames, tuple(horizons))


def split_episodes(split, limit: int = 0) -> Iterator[EpisodeLike]:
    """Episodes of a ``training.data`` split in index order (the first ``limit`` if > 0).

    With a limit, episodes are taken round-robin over swarm sizes so small runs keep both sizes.
    """
    total = len(split)
    indices = list(range(total))
    if 0 < limit < total:
        metas = split.episodes
        by_size: dict[int, list[int]] = {}
        for i in indices:
            by_size.setdefault(int(metas[i].n_robots), []).append(i)
        queues = [by_size[n] for n in sorted(by_size)]
        picked: list[int] = []
        while len(picked) < limit:
            for queue in queues:
                if queue and len(picked) < limit:
                    picked.append(queue.pop(0))
        indices = sorted(picked)
    for i in indices:
        yield split.load(i)


__all__ = [
    "window_end_frames",
    "episode_observations",
    "row_normalised_adjacency",
    "SizeGroup",
    "WindowSet",
    "epoch_batches",
    "build_window_set",
    "split_episodes",
]
