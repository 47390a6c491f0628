"""A robot's state intake: which state messages on ``state/<me>`` it acts on.

The server sends each robot one state per (episode, step), in order: the pre-episode round
(step -1, subscriptions only) and then one per model step. A state is taken only if it decodes
under the run's wire spec, is addressed to this robot, lies inside the run (episodes only move
forward) and is newer than the last one taken; anything else is not this run's server, or a
replay that would step the GRU twice, and is rejected and counted by reason.
"""

from __future__ import annotations

from swarm_runtime import codec
from swarm_runtime.config import RunConfig


class StateIntake:
    """Validation and counts of the states addressed to robot ``me`` across a run."""

    def __init__(self, me: int, cfg: RunConfig, reject) -> None:
        """``reject(reason)``: where a refused message is counted (the robot's one reject table)."""
        self.me, self.cfg, self.reject = me, cfg, reject
        self.rh = codec.run_hash(cfg.run_id)
        self.last_taken = (-1, -2)  # (episode, step) of the newest state taken
        self.taken = 0  # states taken: one per model step, plus one pre-episode round per episode
        self.pre_episode = 0  # of those, the pre-episode rounds (step -1: no agent step)

    def admit(self, payload: bytes, episode: int) -> codec.State | None:
        """The validated state in ``payload`` (the robot being in ``episode``), or None (counted)."""
        try:
            st = codec.decode_state(payload, self.rh, self.cfg.robots, spec=self.cfg.wire)
        except codec.MessageRejected as exc:
            self.reject(exc.reason)
            return None
        if st.sender != self.me:
            self.reject("sender_mismatch")
            return None
        if not (max(episode, 0) <= st.episode < self.cfg.episodes and -1 <= st.step < self.cfg.steps):
            self.reject("out_of_range")
            return None
        if (st.episode, st.step) <= self.last_taken:
            self.reject("stale_state")
            return None
        self.last_taken = (st.episode, st.step)
        self.taken += 1
        if st.step < 0:
            self.pre_episode += 1
        return st
