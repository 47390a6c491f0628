"""Deterministic message faults, applied at the receiver.

Every decision is a pure function of (run seed, episode, directed link or robot, model step): a
link's whole schedule for an episode is drawn from its own ``numpy`` stream seeded by
``SeedSequence([seed, episode, src, dst, salt])``, step by step, so compared controllers (and
repeated runs) see the same faults whatever order messages arrive in, and the episode's length
does not change the faults of its first steps.

Timing model. Robot i's model step s belongs to control tick ``s * ticks + phase_i`` of the model
period (phase 0 unless async updates are on); the runtime does one bus round trip per model step,
so the phase is a logical order: it decides which same-step memories a receiver already sees. A memory sent at step s with delay d is usable by receiver i at its
step ``release = s + d + (1 if phase_src >= phase_dst else 0)``: a clean link delivers h(s) for use
at s + 1 (the contract's "neighbour mean at t uses h of t - 1"), and with async phases a sender that
fires earlier inside the same model period is already visible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarm_runtime.config import FaultConfig

_SALT_LINK = 0x11AC
_SALT_ROBOT = 0x20B0


@dataclass(frozen=True)
class LinkSchedule:
    """Fault schedule of one directed link for one episode: per sent step s."""

    delivered: np.ndarray  # [steps] bool, False = dropped
    release: np.ndarray  # [steps] int64, receiver step at which the message becomes usable


def gilbert_elliott_losses(cfg: FaultConfig, u_state: np.ndarray, u_loss: np.ndarray) -> np.ndarray:
    """Bursty losses [steps] bool from a two-state (good/bad) Markov chain started in 'good', driven
    by the uniform draws ``u_state`` (the chain's move at each step) and ``u_loss`` [steps]."""
    steps = len(u_state)
    lost = np.zeros(steps, dtype=bool)
    bad = False
    for s in range(steps):
        bad = (u_state[s] < cfg.ge_p_good_bad) if not bad else not (u_state[s] < cfg.ge_p_bad_good)
        lost[s] = u_loss[s] < (cfg.ge_loss_bad if bad else cfg.ge_loss_good)
    return lost


class FaultModel:
    """The fault decisions of one episode of one run (cheap to build; caches link schedules)."""

    def __init__(self, cfg: FaultConfig, seed: int, episode: int, steps: int, ticks_per_step: int):
        self.cfg = cfg
        self.seed = int(seed)
        self.episode = int(episode)
        self.steps = int(steps)
        self.ticks = int(ticks_per_step)
        self._links: dict[tuple[int, int], LinkSchedule] = {}
        self._robots: dict[int, tuple[int, np.ndarray]] = {}

    def _robot(self, robot: int) -> tuple[int, np.ndarray]:
        if robot not in self._robots:
            rng = np.random.default_rng(np.random.SeedSequence(
                [self.seed, self.episode, robot, _SALT_ROBOT]))
            phase = int(rng.integers(0, self.ticks))
            skips = rng.random(self.steps) < self.cfg.skip_prob  # [steps]
            if not self.cfg.async_updates:
                phase, skips = 0, np.zeros(self.steps, dtype=bool)
            self._robots[robot] = (phase, skips)
        return self._robots[robot]

    def phase(self, robot: int) -> int:
        """Control tick (0 .. ticks-1) inside each model period at which ``robot`` steps."""
        return self._robot(robot)[0]

    def skips(self, robot: int, step: int) -> bool:
        """Whether ``robot`` skips its model step ``step`` (keeps h, sends nothing)."""
        return bool(self._robot(robot)[1][step]) if 0 <= step < self.steps else False

    def link(self, src: int, dst: int) -> LinkSchedule:
        """The schedule of directed link src -> dst for this episode."""
        key = (src, dst)
        if key not in self._links:
            rng = np.random.default_rng(np.random.SeedSequence(
                [self.seed, self.episode, src, dst, _SALT_LINK]))
            # The draws of one step sit together (row-major), so step s's faults do not depend on
            # the episode's length: a shorter run sees a prefix of a longer one's faults.
            u_loss, u_jitter, u_state = rng.random((self.steps, 3)).T  # [steps] each
            if self.cfg.burst:
                lost = gilbert_elliott_losses(self.cfg, u_state, u_loss)  # [steps]
            else:
                lost = u_loss < self.cfg.loss_prob  # [steps]
            jitter = (u_jitter < self.cfg.jitter_prob).astype(np.int64)  # [steps]
            order = 1 if self.phase(src) >= self.phase(dst) else 0
            release = np.arange(self.steps) + self.cfg.delay_steps + jitter + order  # [steps]
            self._links[key] = LinkSchedule(~lost, release)
        return self._links[key]

    def delivered(self, src: int, dst: int, step: int) -> bool:
        """Whether the memory src sent at ``step`` reaches dst."""
        return bool(self.link(src, dst).delivered[step]) if 0 <= step < self.steps else False

    def release(self, src: int, dst: int, step: int) -> int:
        """Receiver step from which dst may use the memory src sent at ``step``."""
        return int(self.link(src, dst).release[step])

    def newest_expected(self, src: int, dst: int, step: int, after: int) -> int | None:
        """Newest sent step s (after < s) of src whose memory dst holds at its step ``step``.

        The fault model's answer assuming src sent at every step it did not skip; None if none.
        A lockstep receiver waits until it holds exactly this message.
        """
        sched = self.link(src, dst)
        hi = min(step, self.steps - 1)
        for s in range(hi, max(after, -1), -1):
            if sched.delivered[s] and sched.release[s] <= step and not self.skips(src, s):
                return s
        return None
