"""A robot's memory intake: what its Zenoh callback thread shares with its main thread.

Memories (``mem/<j>``) are decoded, validated and filed by the Zenoh callback thread itself (no
hand-off to the main thread). Everything that thread touches lives here, behind one lock: the
episode's ``MemoryInbox``, memories of a future episode (replayed when it starts), the reject
counters, the current model step and the flag saying the main thread waits for a memory (only
then does a filed memory wake it). The robot's main thread reads the inbox through the same lock
(neighbour mean, expected-memory check) and moves the episode on.

A sender publishes each (episode, step) once, in order, and the bus keeps one publisher's order,
so an arrival not newer than the last one taken from its sender is a replay (``replayed``): it is
refused before the fault model (which delays and reorders genuine arrivals at the receiver) and
moves no counter or latency. A memory of a step its sender skips (the fault model is shared) is
refused too (``skipped_step``): it would stand in the neighbour mean for the sender's real newest
memory and push that one out of the inbox.
"""

from __future__ import annotations

import threading
import time
from typing import Iterable

import numpy as np

from swarm_runtime import codec
from swarm_runtime.config import RunConfig
from swarm_runtime.faults import FaultModel
from swarm_runtime.inbox import MemoryInbox

# Every process of a run shares this host's clock, and a memory is sent the moment it exists, so a
# send time outside this window of the receiver's clock is not a real memory (it would also turn
# into an absurd latency sample).
MAX_MEMORY_AGE_NS = 60_000_000_000
MAX_CLOCK_AHEAD_NS = 1_000_000_000


class MemoryIntake:
    """Receiver ``me``'s memory intake across episodes (see module docstring)."""

    def __init__(self, me: int, cfg: RunConfig) -> None:
        self.me, self.cfg = me, cfg
        self.rh = codec.run_hash(cfg.run_id)
        self.lock = threading.Lock()
        self.waiting = False  # the main thread waits for a memory: filing one must wake it
        self.pending: list[codec.Memory] = []  # memories of a future episode, replayed at its start
        self.episode = -1
        self.inbox: MemoryInbox | None = None
        # The episode before, still counting its last memories: a neighbour's memory of an
        # episode's last step can arrive after this robot has moved on (whether it does is timing).
        self.previous: tuple[int, MemoryInbox, int] | None = None  # (episode, inbox, its last step)
        self.current_step = 0  # the model step the main thread is at (for the late-memory count)
        self.rejected: dict[str, int] = {}
        self.link_totals: dict[int, dict] = {}  # per sender, summed over the closed episodes
        self.latencies_us: list[int] = []
        self.last_taken: dict[int, tuple[int, int]] = {}  # per sender: (episode, step) last taken

    # ----- Zenoh callback thread -----
    def file(self, payload: bytes, key_sender: int) -> bool:
        """Validate and file one memory payload received on ``mem/<key_sender>``; returns whether
        the main thread waits for a memory (and must be woken)."""
        with self.lock:
            self._file_locked(payload, key_sender)
            return self.waiting

    def _file_locked(self, payload: bytes, key_sender: int) -> None:
        try:
            msg = codec.decode_memory(payload, self.rh, self.cfg.robots, spec=self.cfg.wire)
        except codec.MessageRejected as exc:
            self._count(exc.reason)
            return
        if key_sender != msg.sender:
            self._count("sender_mismatch")
            return
        if msg.sender == self.me:
            return
        if not (0 <= msg.episode < self.cfg.episodes and 0 <= msg.step < self.cfg.steps):
            self._count("out_of_range")
            return
        age_ns = time.time_ns() - msg.sent_ns
        if not -MAX_CLOCK_AHEAD_NS <= age_ns <= MAX_MEMORY_AGE_NS:
            self._count("bad_timestamp")
            return
        if (msg.episode, msg.step) <= self.last_taken.get(msg.sender, (-1, -1)):
            self._count("replayed")
            return
        if msg.episode >= self.episode - 1 and self._sender_skips(msg):
            self._count("skipped_step")
            return
        self.last_taken[msg.sender] = (msg.episode, msg.step)
        if msg.episode > self.episode:
            # Early memories of the next episode are kept for its start; a flood of them is not.
            if len(self.pending) >= 4 * self.cfg.robots:
                self._count("backlog")
                return
            self.pending.append(msg)
        elif msg.episode == self.episode and self.inbox is not None:
            self._offer(msg, self.inbox, self.current_step)
        elif self.previous is not None and msg.episode == self.previous[0]:
            self._offer(msg, self.previous[1], self.previous[2])  # counted; never used
        else:  # two episodes old: nothing left to count it in
            self._count("stale_episode")

    def _sender_skips(self, msg: codec.Memory) -> bool:
        """Whether the fault model says ``msg``'s sender skips (sends nothing at) its step."""
        if self.inbox is not None and msg.episode == self.episode:
            faults = self.inbox.faults
        elif self.previous is not None and msg.episode == self.previous[0]:
            faults = self.previous[1].faults
        else:  # a future episode's model (cheap: its schedules are drawn on demand)
            cfg = self.cfg
            faults = FaultModel(cfg.fault, cfg.seed, msg.episode, cfg.steps, cfg.ticks_per_step)
        return faults.skips(msg.sender, msg.step)

    def _offer(self, msg: codec.Memory, inbox: MemoryInbox, current_step: int) -> None:
        latency_us = max(0, (time.time_ns() - msg.sent_ns) // 1000)
        inbox.offer(msg.sender, msg.step, msg.h, latency_us, current_step)

    def _count(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    # ----- main thread -----
    def reject(self, reason: str) -> None:
        """Count a message the main thread rejected (state, control) under ``reason``."""
        with self.lock:
            self._count(reason)

    def start_episode(self, episode: int, faults: FaultModel, subscribed: Iterable[int]) -> None:
        """Close the current episode and open ``episode`` with the robot's ``faults`` model;
        ``subscribed``: senders whose subscription exists already (made before this episode)."""
        with self.lock:
            self._close_episode_locked()
            self.episode = episode
            self.inbox = MemoryInbox(self.me, faults, self.cfg.wire.memory_width)
            self.current_step = 0
            for j in subscribed:
                self.inbox.subscribed_after[j] = -1
            pending, self.pending = self.pending, []
            for msg in pending:
                if msg.episode == episode:
                    self._offer(msg, self.inbox, self.current_step)
                elif msg.episode > episode:
                    self.pending.append(msg)

    def run_totals(self) -> tuple[dict[str, int], dict[int, dict], list[int]]:
        """Close the open episode; copies of the reject counts, the per-sender link counters and
        the memory latencies (us) of the whole run (callbacks may still be filing)."""
        with self.lock:
            self._close_episode_locked(keep_counting=False)
            return (dict(self.rejected), {j: dict(v) for j, v in self.link_totals.items()},
                    list(self.latencies_us))

    def _close_episode_locked(self, *, keep_counting: bool = True) -> None:
        """Move the open episode to ``previous`` (or, at the run's end, to the totals) and add the
        one it replaces to the totals."""
        if self.previous is not None:
            self._add_to_totals(self.previous[1])
            self.previous = None
        if self.inbox is None:
            return
        if keep_counting:
            self.previous = (self.episode, self.inbox, self.current_step)
        else:
            self._add_to_totals(self.inbox)
        self.inbox = None

    def _add_to_totals(self, inbox: MemoryInbox) -> None:
        for j, st in inbox.stats.items():
            tot = self.link_totals.setdefault(j, {k: 0 for k in vars(st)})
            for k, v in vars(st).items():
                tot[k] += v
        self.latencies_us.extend(inbox.latencies_us)

    def listen(self, dropped: Iterable[int], new: Iterable[int], step: int) -> None:
        """Tell the inbox about subscriptions: ``dropped`` senders are forgotten, ``new`` ones
        ignore their messages of steps <= ``step`` (told before the subscription exists, since
        callbacks may fire at once)."""
        with self.lock:
            for j in dropped:
                self.inbox.subscribed_after.pop(j, None)
            for j in new:
                self.inbox.subscribed_after[j] = max(step, -1)

    def neighbor_mean(self, neighbors, alive, step: int) -> tuple[np.ndarray, list[int]]:
        """Mean [memory_width] of the newest usable memory of each live neighbour at ``step``, and the ids used."""
        with self.lock:
            return self.inbox.neighbor_mean(neighbors, alive, step)

    def still_missing(self, neighbors, alive, step: int) -> bool:
        """Whether an expected memory is missing; if so, memories filed from now on wake the main
        thread (until ``stop_waiting``)."""
        with self.lock:
            self.waiting = bool(self.inbox.missing(neighbors, alive, step))
            return self.waiting

    def stop_waiting(self) -> None:
        """The main thread no longer waits for memories."""
        with self.lock:
            self.waiting = False
