"""The robots' plan decisions in the run record: ``robots/<id>.plans.msgpack``.

A robot flying a planning controller appends one entry per replanning step, flushed as it goes
(a robot that is killed leaves its decisions so far)::

    [robot, episode, step, plan index, scores: P little-endian float32 bytes]

``load_decisions`` reads every robot's file back into ``plan_index [E, T, N]`` (-1 where a robot
did not replan) and ``plan_scores [E, T, N, P]`` (NaN there); an entry that does not fit the run
(another robot's id, a step outside the run, a second entry for the same step, a plan index
outside its scores) is counted as rejected, not used.
"""

from __future__ import annotations

from pathlib import Path

import msgpack
import numpy as np

PLANS_SUFFIX = ".plans.msgpack"
NO_PLAN = -1


def plans_path(run_dir: Path, robot: int) -> Path:
    return Path(run_dir) / "robots" / f"{robot}{PLANS_SUFFIX}"


class DecisionLog:
    """Robot ``robot``'s append-only decision file, opened at its first decision."""

    def __init__(self, run_dir: Path, robot: int):
        self.path, self.robot, self.file = plans_path(run_dir, robot), robot, None

    def write(self, episode: int, step: int, index: int, scores: np.ndarray) -> None:
        if self.file is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.file = open(self.path, "ab")
        self.file.write(msgpack.packb([self.robot, episode, step, int(index),
                                       np.ascontiguousarray(scores, dtype="<f4").tobytes()], use_bin_type=True))
        self.file.flush()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()


def load_decisions(run_dir: Path, episodes: int, steps: int, robots: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(plan_index [E, T, N] int16, plan_scores [E, T, N, P] float32, rejected entries); P is the
    first valid entry's score count (0 when no robot planned)."""
    from swarm_runtime.record import iter_stream

    entries = []
    rejected = 0
    for robot in range(robots):
        for entry in iter_stream(plans_path(run_dir, robot)):
            ok = (isinstance(entry, list) and len(entry) == 5 and all(type(v) is int for v in entry[:4])
                  and isinstance(entry[4], bytes) and len(entry[4]) % 4 == 0 and len(entry[4]) > 0)
            if ok and entry[0] == robot and 0 <= entry[1] < episodes and 0 <= entry[2] < steps:
                entries.append(entry)
            else:
                rejected += 1
    n_plans = len(entries[0][4]) // 4 if entries else 0
    index = np.full((episodes, steps, robots), NO_PLAN, dtype=np.int16)  # [E, T, N]
    scores = np.full((episodes, steps, robots, n_plans), np.nan, dtype=np.float32)  # [E, T, N, P]
    for robot, e, t, plan, raw in entries:
        values = np.frombuffer(raw, dtype="<f4")
        if values.size != n_plans or not 0 <= plan < n_plans or index[e, t, robot] != NO_PLAN \
                or not np.isfinite(values).all():
            rejected += 1
            continue
        index[e, t, robot] = plan
        scores[e, t, robot] = values
    return index, scores, rejected
