"""Batched 2-D point-mass swarm: episodes x robots, numpy, vectorised over both.

Dynamics per model step (dt = 0.1 s), for every active robot, in the normalised frame:

    a    = flocking_acceleration(neighbours from the communication graph, separation from the
           n_avoid nearest sensed robots, task vector, episode gains) + wall containment
    v'   = clip_norm(v + dt a + kick + process_noise * xi,  V_MAX),   xi ~ N(0, I)
    p'   = p + dt v_ref v',   then clipped to [0, 1]^2 (the outward velocity component is zeroed)

Inactive robots are frozen (v = 0), have no edges, are not sensed and are excluded from labels.
Frame t of an episode stores the state before step t; labels[t] = collective_state(frame t).
Randomised per episode (all from the caller's Generator, episode after episode; or one Generator
per episode with ``simulate_episodes``): initial layout (flock / mill / split / scatter) with its
gain scales, gains (uniform in the configured ranges, or exactly nominal with nominal_gain_prob),
task gain (task's range), targets, the small-world graph, robot dropouts (and rejoins),
velocity kicks to a random subset of robots and within-episode regime switches (the world's
``regime_switches``). Positions advance by dt * cfg.v_ref * v. See docs/world.md.

This module holds the episode batch and the simulator loop; the configuration is in
``pointmass_config``, the per-episode draws in ``pointmass_draws`` and the model step (reference
and fast path) in ``pointmass_step``. Their public names are re-exported here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from physics_server.collective import collective_state
from physics_server.graphs import KNN_K, MAX_DEGREE, get_graph, mutual_from_nearest, neighbour_slots
from physics_server.observation import build_observation
from physics_server.pointmass_config import LAYOUT_GAIN_SCALES, LAYOUTS, PointMassConfig
from physics_server.pointmass_draws import draw_episode
from physics_server.pointmass_step import (SENSED_D2, advance, fast_step, integrate, nearest_slots,
                                           neighbour_mean, pack_gains, pair_distances2,
                                           pair_geometry, pair_workspace, separation_pairs,
                                           slot_acceleration, swarm_acceleration)
from physics_server.tasks import get_task

__all__ = [  # the simulator, plus the config and step building blocks re-exported from here
    "EpisodeBatch", "simulate", "simulate_episodes",
    "LAYOUTS", "LAYOUT_GAIN_SCALES", "PointMassConfig",
    "advance", "fast_step", "integrate", "nearest_slots", "neighbour_mean", "pack_gains",
    "pair_distances2", "pair_geometry", "pair_workspace", "separation_pairs", "slot_acceleration",
    "swarm_acceleration",
]


@dataclass
class EpisodeBatch:
    """E episodes of T frames and N robots (fields and dtypes as in docs/contracts.md)."""

    positions: np.ndarray     # [E, T, N, 2] float32
    velocities: np.ndarray    # [E, T, N, 2] float32
    task_vectors: np.ndarray  # [E, T, N, 2] float32 (0 for inactive robots)
    active: np.ndarray        # [E, T, N] bool
    adjacency: np.ndarray     # [E, T, N, N] bool
    targets: np.ndarray       # [E, N, 2] float32 (NaN for flocking)
    labels: np.ndarray        # [E, T, 10] float32
    gains: np.ndarray         # [E, 4] float32 (alignment, cohesion, separation, cruise)

    def observations(self) -> np.ndarray:
        """Observations [E, T, N, 10] float32 (physics_server.observation)."""
        return build_observation(self.positions, self.velocities, self.task_vectors, self.active)



def _heading_vectors(q: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Flocking task vectors q [E, N, 2] rotated by each episode's heading angle [E]."""
    cos, sin = np.cos(angle)[:, None], np.sin(angle)[:, None]  # [E, 1]
    return np.stack([cos * q[..., 0] - sin * q[..., 1], sin * q[..., 0] + cos * q[..., 1]], axis=-1)


def simulate(cfg: PointMassConfig, *, task: str, n_robots: int, graph: str, n_episodes: int,
             rng: np.random.Generator) -> EpisodeBatch:
    """Simulate n_episodes episodes of n_robots robots; deterministic given ``rng``.

    task: a name in physics_server.tasks; graph: a name in physics_server.graphs. The episodes'
    random draws are taken from ``rng`` one episode after another, so this equals
    ``simulate_episodes(cfg, ..., rngs=[rng] * n_episodes)``.
    """
    if n_episodes < 1:
        raise ValueError(f"need n_episodes >= 1, got {n_episodes}")
    return simulate_episodes(cfg, task=task, n_robots=n_robots, graph=graph,
                             rngs=[rng] * n_episodes)


def simulate_episodes(cfg: PointMassConfig, *, task: str, n_robots: int, graph: str,
                      rngs: list[np.random.Generator]) -> EpisodeBatch:
    """Simulate one episode per Generator in ``rngs`` as one vectorised batch.

    Episode e uses only rngs[e] (drawn in order), so row e equals
    ``simulate(cfg, ..., n_episodes=1, rng=<a fresh copy of rngs[e]>)``: a writer that gives every
    episode its own seed can still simulate a whole group in one call.
    """
    rows = draw_rows(cfg, task=task, n_robots=n_robots, graph=graph, rngs=rngs)
    run = run_rows(rows, rows.initial_state(), 0, cfg.steps, rows.law_schedule)
    return rows.episode_batch(run)


@dataclass
class Rows:
    """The draws of E simulated rows (episodes) as the step loop reads them.

    Rows of one episode repeated (``repeat``) share every draw, so a batch of them differs only by
    the law schedule it is run with (the counterfactual branches of physics_server.branches).
    """

    cfg: PointMassConfig
    task: str
    graph: str
    pos0: np.ndarray          # [E, N, 2] initial positions
    vel0: np.ndarray          # [E, N, 2] initial velocities (0 for robots inactive at frame 0)
    targets: np.ndarray       # [E, N, 2]
    static_adj: np.ndarray    # [E, N, N] (all False for a dynamic graph)
    gains: np.ndarray         # [E, 4] the episode's drawn gains
    active: np.ndarray        # [E, T, N]
    impulse: np.ndarray       # [E, T, N, 2] kicks + process noise
    law_schedule: np.ndarray  # [T, 5, E, 1] per-frame law gains, pack_gains order
    heading: np.ndarray       # [E, T] flocking heading angle, 0 = +x
    targets_at: np.ndarray    # [E, T, N, 2] targets at each frame (regime switches shift them)

    @property
    def n_rows(self) -> int:
        """Rows E."""
        return int(self.pos0.shape[0])

    @property
    def n_robots(self) -> int:
        """Robots N."""
        return int(self.pos0.shape[1])

    def initial_state(self) -> np.ndarray:
        """The state before step 0: [4, E, N] float64 planes (x, y, vx, vy)."""
        return np.ascontiguousarray(np.moveaxis(np.concatenate([self.pos0, self.vel0], axis=-1), -1, 0))

    def repeat(self, row: int, count: int) -> "Rows":
        """``count`` copies of row ``row`` (every draw identical)."""
        def rep(a: np.ndarray, axis: int = 0) -> np.ndarray:
            return np.ascontiguousarray(np.repeat(np.take(a, [row], axis=axis), count, axis=axis))
        return Rows(cfg=self.cfg, task=self.task, graph=self.graph, pos0=rep(self.pos0), vel0=rep(self.vel0),
                    targets=rep(self.targets), static_adj=rep(self.static_adj), gains=rep(self.gains),
                    active=rep(self.active), impulse=rep(self.impulse),
                    law_schedule=rep(self.law_schedule, axis=2), heading=rep(self.heading),
                    targets_at=rep(self.targets_at))

    def static_adjacency(self, frames: slice) -> np.ndarray:
        """Adjacency [E, F, N, N] of a fixed graph at ``frames``, masked by the active sets."""
        act = self.active[:, frames]  # [E, F, N]
        return self.static_adj[:, None] & act[..., :, None] & act[..., None, :]

    def episode_batch(self, run: "RunFrames") -> EpisodeBatch:
        """The EpisodeBatch of a run over every frame (labels computed here)."""
        out_pos, out_vel = run.state[..., :2], run.state[..., 2:]  # [E, T, N, 2] views
        adjacency = run.adjacency if run.adjacency is not None else self.static_adjacency(slice(None))
        labels = collective_state(out_pos, out_vel, self.active, run.task_vectors, self.task)  # [E, T, 10]
        return EpisodeBatch(positions=np.ascontiguousarray(out_pos),
                            velocities=np.ascontiguousarray(out_vel), task_vectors=run.task_vectors,
                            active=self.active, adjacency=adjacency,
                            targets=self.targets.astype(np.float32), labels=labels,
                            gains=self.gains.astype(np.float32))


@dataclass
class RunFrames:
    """Frames start..stop-1 of a run (frame t = the state before step t), as stored."""

    state: np.ndarray             # [E, F, N, 4] float32 (x, y, vx, vy)
    task_vectors: np.ndarray      # [E, F, N, 2] float32 (0 for inactive robots)
    adjacency: np.ndarray | None  # [E, F, N, N] bool for a dynamic graph; None for a fixed one
    snapshots: dict[int, np.ndarray]  # frame -> exact float64 state [4, E, N] before that step


def draw_rows(cfg: PointMassConfig, *, task: str, n_robots: int, graph: str,
              rngs: list[np.random.Generator]) -> Rows:
    """Every draw of one episode per Generator (``draw_episode``), stacked into ``Rows``."""
    task_spec = get_task(task)
    graph_kind = get_graph(graph)
    if n_robots < 2 or len(rngs) < 1:
        raise ValueError(f"need n_robots >= 2 and at least one episode, got {n_robots}, {len(rngs)}")
    if not graph_kind.dynamic and graph == "small_world" and n_robots < MAX_DEGREE + 1:
        raise ValueError(f"small_world needs n_robots >= {MAX_DEGREE + 1}, got {n_robots}")
    # --- per-episode randomisation (a loop over episodes only, never over steps or robots) ---
    draws = [draw_episode(cfg, task_spec, graph_kind, n_robots, r) for r in rngs]
    stacked = {k: np.stack([d[k] for d in draws]) for k in draws[0]}
    active = stacked["active"]  # [E, T, N]
    targets = stacked["targets"]  # [E, N, 2]
    targets_at = targets[:, None] + stacked["target_shift"][:, :, None, :]  # [E, T, N, 2]
    if cfg.regime_switches[1] > 0:
        targets_at = np.clip(targets_at, 0.05, 0.95)
    return Rows(cfg=cfg, task=task, graph=graph, pos0=stacked["pos"],
                vel0=np.where(active[:, 0, :, None], stacked["vel"], 0.0), targets=targets,
                static_adj=stacked["static_adj"], gains=stacked["gains"], active=active,
                impulse=stacked["impulse"],
                law_schedule=np.ascontiguousarray(stacked["law_gains"].transpose(1, 2, 0)[..., None]),
                heading=stacked["heading"], targets_at=targets_at)


def run_rows(rows: Rows, state: np.ndarray, start: int, stop: int, law_schedule: np.ndarray,
             snapshot_frames: tuple[int, ...] = ()) -> RunFrames:
    """Run the step loop from ``state`` (the float64 state [4, E, N] before step ``start``) and
    record frames start..stop-1; law_schedule [T, 5, E, 1] gives each row's gains per frame.

    snapshot_frames: frames whose exact float64 state (before their step) is kept. The last
    recorded frame is not stepped from (its step would be discarded).
    """
    cfg, task_spec, graph_kind = rows.cfg, get_task(rows.task), get_graph(rows.graph)
    n_ep, n, steps = rows.n_rows, rows.n_robots, cfg.steps
    if not 0 <= start < stop <= steps:
        raise ValueError(f"need 0 <= start < stop <= {steps}, got {start}, {stop}")
    active, heading = rows.active, rows.heading
    n_frames = stop - start
    out_state = np.empty((n_ep, n_frames, n, 4), dtype=np.float32)  # frames, cast as stored
    out_task = np.empty((n_ep, n_frames, n, 2), dtype=np.float32)
    switching = cfg.regime_switches[1] > 0
    offset = (np.arange(n_ep) * n)[:, None, None]  # [E, 1, 1] flat robot index of robot 0
    out_adj = np.empty((n_ep, n_frames, n, n), dtype=bool) if graph_kind.dynamic else None
    if not graph_kind.dynamic:  # fixed graph: slots once, masked by the active set per step
        static_idx, static_mask = neighbour_slots(rows.static_adj, MAX_DEGREE)  # [E, N, K]
        nbr_flat = (static_idx + offset).reshape(n_ep * n, -1)  # [E*N, K]
        static_mask = static_mask.reshape(n_ep * n, -1)  # [E*N, K]
    constant_q = not task_spec.has_targets  # flocking: q is the same within a heading segment
    q = None
    if constant_q:
        q = _heading_vectors(task_spec.task_vectors(rows.pos0, rows.targets), heading[:, start])
    work = pair_workspace(n_ep, n)
    knn_k = min(KNN_K, n - 1)  # small swarms have fewer candidates
    snapshots: dict[int, np.ndarray] = {}
    for t in range(start, stop):
        act = active[:, t]  # [E, N]
        if t in snapshot_frames:
            snapshots[t] = state.copy()
        pairs = pair_geometry(state[0], state[1], act, work)  # dx, dy, d2 [E, N, N]
        if graph_kind.dynamic:  # mutual kNN from the same distances
            knn_idx = np.argpartition(pairs[2], knn_k - 1, axis=-1)[..., :knn_k]  # [E, N, k]
            knn_ok = np.take_along_axis(pairs[2], knn_idx, axis=-1) < SENSED_D2  # [E, N, k]
            out_adj[:, t - start], nbr_mask = mutual_from_nearest(knn_idx, knn_ok, n)  # [E, N, N], [E, N, k]
            nbr_op = neighbour_mean((knn_idx + offset).reshape(n_ep * n, -1),
                                    nbr_mask.reshape(n_ep * n, -1))
        elif t == start or not np.array_equal(act, active[:, t - 1]):  # the active set changed
            act_flat = act.reshape(-1)  # [E*N]
            nbr_op = neighbour_mean(nbr_flat, static_mask & act_flat[nbr_flat] & act_flat[:, None])
        if not constant_q:
            q = task_spec.task_vectors(state[:2].transpose(1, 2, 0), rows.targets_at[:, t])  # [E, N, 2]
        elif t > start and switching and not np.array_equal(heading[:, t], heading[:, t - 1]):
            q = _heading_vectors(task_spec.task_vectors(rows.pos0, rows.targets), heading[:, t])  # [E, N, 2]
        q_act = np.where(act[..., None], q, 0.0)  # [E, N, 2]
        out_state[:, t - start], out_task[:, t - start] = state.transpose(1, 2, 0), q_act
        if t + 1 < stop:
            state = fast_step(state, q_act.transpose(2, 0, 1), act, active[:, t + 1], nbr_op,
                              law_schedule[t], rows.impulse[:, t].transpose(2, 0, 1), pairs, cfg.dt,
                              cfg.n_avoid, cfg.v_ref)
    return RunFrames(state=out_state, task_vectors=out_task, adjacency=out_adj, snapshots=snapshots)
