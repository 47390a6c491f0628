"""Label-budget draws: which train/label-pool episodes a ridge probe may read labels from.

A draw is a function of the episode *metadata* (task, training swarm size, index) and a seed only:
the label arrays are never touched, so subset selection cannot depend on label values (paper,
"Matched comparison and leakage controls").  Within one draw the subsets are nested
(6 in 12 in 24): each draw fixes one stratified ordering of the pool and a budget k takes its first
k episodes.  The same draws are used for every method and seed.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np


class EpisodeMetaLike(Protocol):
    """What a draw may read about an episode: its index, task and swarm size (never labels)."""

    index: int
    task: str
    n_robots: int


@dataclass(frozen=True)
class LabelDraw:
    """One nested draw: ``subsets[k]`` is the sorted tuple of pool episode indices for budget k."""

    draw: int
    order: tuple[int, ...]  # stratified ordering of the pool; budget k = first k entries
    subsets: dict[int, tuple[int, ...]]


def stratified_order(episodes: Sequence[EpisodeMetaLike], rng: np.random.Generator) -> list[int]:
    """Round-robin ordering over (task, n_robots) strata, each stratum shuffled by ``rng``.

    Every prefix of the ordering is as balanced over the strata as the pool allows (stratum counts
    differ by at most one until a stratum runs out), so any prefix is a stratified subset and
    shorter prefixes are nested in longer ones.
    """
    strata: dict[tuple[str, int], list[int]] = defaultdict(list)
    for meta in episodes:
        strata[(str(meta.task), int(meta.n_robots))].append(int(meta.index))
    keys = sorted(strata)  # deterministic before shuffling
    queues = [list(rng.permutation(sorted(strata[key]))) for key in keys]
    # Stratum visiting order is shuffled once per draw so that, when a budget is not a multiple
    # of the stratum count, the strata receiving the extra episode vary between draws.
    visit = [int(i) for i in rng.permutation(len(keys))]
    order: list[int] = []
    while any(queues):
        for stratum in visit:
            if queues[stratum]:
                order.append(int(queues[stratum].pop(0)))
    return order


def draw_label_subsets(
    episodes: Sequence[EpisodeMetaLike],
    budgets: Sequence[int],
    n_draws: int,
    seed: int,
) -> list[LabelDraw]:
    """Return ``n_draws`` nested, task-and-size-stratified label subsets of the pool.

    ``episodes`` is the pool's metadata list (objects with ``index``, ``task``, ``n_robots``);
    labels are not an input.  Raises ``ValueError`` if a budget exceeds the pool or the budgets are
    not strictly increasing.
    """
    budgets = [int(k) for k in budgets]
    if not budgets or any(k <= 0 for k in budgets) or sorted(set(budgets)) != budgets:
        raise ValueError(f"label budgets must be positive and strictly increasing, got {budgets}")
    if budgets[-1] > len(episodes):
        raise ValueError(
            f"label budget {budgets[-1]} exceeds the label pool of {len(episodes)} episodes"
        )
    if n_draws <= 0:
        raise ValueError(f"n_draws must be positive, got {n_draws}")
    # One child stream per draw: draw d is the same whatever n_draws is.
    children = np.random.SeedSequence(int(seed)).spawn(int(n_draws))
    draws = []
    for d, child in enumerate(children):
        order = stratified_order(episodes, np.random.default_rng(child))
        subsets = {k: tuple(sorted(order[:k])) for k in budgets}
        draws.append(LabelDraw(draw=d, order=tuple(order), subsets=subsets))
    return draws


def union_of_draws(draws: Sequence[LabelDraw]) -> list[int]:
    """Sorted pool indices used by any budget of any draw (the episodes whose features are needed)."""
    used: set[int] = set()
    for draw in draws:
        for subset in draw.subsets.values():
            used.update(subset)
    return sorted(used)
