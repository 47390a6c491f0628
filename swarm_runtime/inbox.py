"""Receiver-side memory inbox: fault filtering, delay buffering, newest-by-step selection, stats.

A robot owns one ``MemoryInbox`` per episode. ``offer`` applies the fault model to an incoming,
already validated memory message (drop or buffer until its release step); ``usable`` gives, per
neighbour, the newest buffered memory released by the current step. Messages sent at or before the
step a subscription was made are ignored (whether they raced in is timing, not fault model), which
keeps lockstep runs repeatable.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from swarm_runtime.faults import FaultModel


@dataclass
class LinkStats:
    """Counters of one incoming directed link (sender -> this robot)."""

    received: int = 0
    delivered: int = 0
    dropped: int = 0
    late: int = 0
    used: int = 0
    ignored: int = 0


@dataclass
class _Held:
    step: int
    h: np.ndarray  # [memory_width]


@dataclass
class MemoryInbox:
    """Fault-filtered buffer of neighbours' memories for receiver ``me`` in one episode;
    ``memory_width``: floats of one memory (``WireSpec.memory_width``)."""

    me: int
    faults: FaultModel
    memory_width: int
    subscribed_after: dict[int, int] = field(default_factory=dict)
    stats: dict[int, LinkStats] = field(default_factory=lambda: defaultdict(LinkStats))
    latencies_us: list[int] = field(default_factory=list)
    _held: dict[int, dict[int, _Held]] = field(default_factory=lambda: defaultdict(dict))

    def offer(self, sender: int, step: int, h: np.ndarray, latency_us: int, current_step: int) -> None:
        """Take one validated memory of ``sender`` sent at ``step``; the receiver is at ``current_step``."""
        link = self.stats[sender]
        link.received += 1
        self.latencies_us.append(int(latency_us))
        if step <= self.subscribed_after.get(sender, -1) or not 0 <= step < self.faults.steps:
            link.ignored += 1
            return
        if not self.faults.delivered(sender, self.me, step):
            link.dropped += 1
            return
        link.delivered += 1
        if self.faults.release(sender, self.me, step) < current_step:
            link.late += 1  # arrived after the step at which it should have been usable
        self._held[sender][step] = _Held(step, h)

    def holds(self, sender: int, step: int) -> bool:
        """Whether the (delivered) memory of ``sender`` from ``step`` is buffered."""
        return step in self._held.get(sender, {})

    def newest(self, sender: int, current_step: int) -> _Held | None:
        """Newest buffered memory of ``sender`` released by ``current_step``; prunes older ones."""
        held = self._held.get(sender)
        if not held:
            return None
        best = None
        for step, item in held.items():
            if self.faults.release(sender, self.me, step) <= current_step and (best is None or step > best.step):
                best = item
        if best is not None:  # older messages can never win again: drop them
            for step in [s for s in held if s < best.step]:
                del held[step]
        return best

    def neighbor_mean(self, neighbors, alive, current_step: int) -> tuple[np.ndarray, list[int]]:
        """Mean [memory_width] of the newest usable memory of each live neighbour (zero if none), ids used."""
        rows, used = [], []
        for j in neighbors:
            if j not in alive:
                continue
            item = self.newest(j, current_step)
            if item is not None:
                rows.append(item.h)
                used.append(j)
                self.stats[j].used += 1
        if not rows:
            return np.zeros(self.memory_width, dtype=np.float32), used
        return np.mean(np.stack(rows), axis=0, dtype=np.float32), used  # [memory_width]

    def missing(self, neighbors, alive, current_step: int) -> list[tuple[int, int]]:
        """(sender, step) pairs the fault model says this receiver holds now but it does not yet."""
        out = []
        for j in neighbors:
            if j not in alive:
                continue
            s = self.faults.newest_expected(j, self.me, current_step, self.subscribed_after.get(j, -1))
            if s is not None and not self.holds(j, s):
                out.append((j, s))
        return out
