"""Bus-free world engine of the distributed runtime: a swarm of cf2x drones in PyBullet.

The engine owns the physical world and its clocks (240 Hz physics, 40 Hz control, 0.1 s model
step); ``swarm_runtime/server_node.py`` puts it on the bus. Agents live in the normalised planar
frame of ``physics_server.units``; the drones hold a fixed altitude that the agents never see.
A robot's command is the flocking law's normalised planar acceleration ``a``; the engine turns it
into a velocity set-point ``v_sp = v_t + a * model_dt`` (v_t: the velocity of the last model-step
frame; clipped to ``v_max``) and the vectorised DSL PID tracks it.
Contract: docs/contracts.md, section "Physics server engine"; model and figures: docs/physics.md.
The configuration is ``physics_server.engine_config``, the view / record types are
``physics_server.engine_record``; both are re-exported here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from physics_server import graphs
from physics_server.collective import collective_state, utility
from physics_server.crazyflie.control import VectorDSLPID
from physics_server.crazyflie.world import CrazyflieWorld
from physics_server.engine_config import EngineConfig
from physics_server.engine_record import RECORD_FIELDS, EngineRecord, EngineView
from physics_server.flocking import arena_containment_acceleration
from physics_server.observation import build_observation
from physics_server.tasks import get_task
from physics_server.worlds import DEFAULT_WORLD, get_world

__all__ = [  # the engine and its helpers, plus the config and record types re-exported from here
    "SwarmEngine", "spread_layout", "nearest_active", "EngineConfig", "EngineRecord", "EngineView",
    "VEL_INTEGRAL_SHARE", "VEL_INTEGRAL_LEASH_M", "LAYOUT_SPACING", "N_SENSED", "LAYOUT_JITTER",
    "LANDED_ALTITUDE_M",
]

VEL_INTEGRAL_SHARE = 0.1
"""Integral action on the planar velocity error as a share of the DSL position gain (Ki = 0.04 N/m).
Without it rotor drag leaves a ~3 % steady speed lag; 0.1 removes it (to ~1 %) for ~5 % more overshoot
on a set-point step (22 % instead of 17 %, docs/physics.md)."""
VEL_INTEGRAL_LEASH_M = 0.2
"""Bound of the integrated planar velocity error (m), so a blocked drone does not wind up."""
LAYOUT_SPACING = get_world(DEFAULT_WORLD).pointmass.layout_spacing
"""Start grid pitch, arena units: the default world's point-mass layout spacing (v2: 0.16 = 1.6 m)."""
N_SENSED = get_world(DEFAULT_WORLD).pointmass.n_avoid
"""Nearest active robots each robot senses for separation (as in the point-mass episodes)."""
LAYOUT_JITTER = 0.2
"""Uniform start jitter per axis, as a fraction of the pitch (pairs stay >= 0.6 pitch apart)."""
LANDED_ALTITUDE_M = 0.05
"""A deactivated drone whose descent set-point reached the ground cuts its motors below this height."""


def spread_layout(n: int, task: str, rng: np.random.Generator, spacing: float = LAYOUT_SPACING) -> np.ndarray:
    """Start positions [N, 2] (normalised): a jittered grid with pitch ``spacing`` (arena units).

    Like the point-mass "flock" layout (same spacing, same random centre: left part of the arena for
    flocking, which cruises along +x, the middle otherwise), but on a grid so that no two drones
    start closer than ``(1 - 2 * LAYOUT_JITTER) * spacing``: uniform disk samples would put rigid
    bodies inside each other. The centre is clamped so the whole block fits in the arena.
    """
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    pitch = min(spacing, 0.8 / max(cols - 1, 1))  # large swarms shrink the pitch to fit the arena
    grid = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), axis=-1).reshape(-1, 2)[:n]  # [N, 2]
    grid = (grid - grid.mean(axis=0)) * pitch  # [N, 2], centred
    jitter = rng.uniform(-LAYOUT_JITTER * pitch, LAYOUT_JITTER * pitch, size=grid.shape)  # [N, 2]
    x_range = (0.15, 0.45) if task == "flocking" else (0.25, 0.75)
    centre = np.array([rng.uniform(*x_range), rng.uniform(0.25, 0.75)])  # [2]
    half = np.abs(grid).max(axis=0) + LAYOUT_JITTER * pitch  # [2]
    centre = np.clip(centre, 0.05 + half, 0.95 - half)
    return grid + jitter + centre


def nearest_active(pos: np.ndarray, active: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Relative positions [N, M, 2] and mask [N, M] of each robot's m nearest active robots.

    Nearest first (ties by index); inactive robots sense and are sensed by none. The same set the
    point-mass simulator feeds to the separation term.
    """
    n = len(active)
    diff = pos[None, :, :] - pos[:, None, :]  # [N, N, 2], diff[i, j] = p_j - p_i
    dist2 = np.einsum("ijd,ijd->ij", diff, diff)  # [N, N]
    valid = active[:, None] & active[None, :] & ~np.eye(n, dtype=bool)  # [N, N]
    dist2 = np.where(valid, dist2, np.inf)
    order = np.argsort(dist2, axis=1, kind="stable")[:, :min(m, n - 1)]  # [N, M]
    mask = np.take_along_axis(dist2, order, axis=1) < np.inf  # [N, M]
    rel = np.take_along_axis(diff, order[:, :, None], axis=1)  # [N, M, 2]
    return np.where(mask[:, :, None], rel, 0.0), mask


class SwarmEngine:
    """A cf2x swarm in PyBullet behind the engine contract (reset / observe / apply / advance)."""

    def __init__(self, config: EngineConfig) -> None:
        self.config = config
        n = config.n_robots
        self._task = get_task(config.task)
        self._graph = graphs.get_graph(config.graph)
        self._world = CrazyflieWorld(n, config.physics_hz, gui=config.gui, drag=config.drag)
        self._pid = VectorDSLPID(n, 1.0 / config.control_hz)
        self._frames: list[dict[str, np.ndarray]] = []
        self._episode_ready = False

    # -- episode -------------------------------------------------------------------------------
    def reset(self, episode_seed: int) -> None:
        """Start an episode: drones at rest at the spread layout, targets, graph, an empty record."""
        cfg, n = self.config, self.config.n_robots
        rng = np.random.default_rng([cfg.seed, int(episode_seed)])
        start = spread_layout(n, cfg.task, rng, cfg.layout_spacing)  # [N, 2] normalised
        self._targets = np.asarray(self._task.assign_targets(start, rng), dtype=np.float64)  # [N, 2]
        self._static_adjacency = None if self._graph.dynamic else self._graph.build(n, rng)  # [N, N]
        xyz = np.column_stack([start * cfg.arena_side_m, np.full(n, cfg.altitude_m)])  # [N, 3] m
        self._world.reset(xyz)
        self._pid.reset()
        self._active = np.ones(n, dtype=bool)
        self._accel = np.zeros((n, 2))  # [N, 2] commanded normalised acceleration
        self._v_sp = np.zeros((n, 3))  # [N, 3] velocity set-point, m/s (z stays 0)
        self._pos_sp = xyz.copy()  # [N, 3] position set-point handed to the PID, m
        self._vel_err_int = np.zeros((n, 2))  # [N, 2] integrated planar velocity error, m
        self._land_z = np.full(n, cfg.altitude_m)  # [N] descent set-point of dead drones, m
        self._tick = 0
        self._frames = []
        self._episode_ready = True
        self._append_frame()

    @property
    def model_step(self) -> int:
        """Model steps completed since reset."""
        return self._tick // self.config.ticks_per_model_step

    @property
    def sim_time(self) -> float:
        """Simulated seconds since reset."""
        return self._tick / self.config.control_hz

    @property
    def active(self) -> np.ndarray:
        """Active mask [N] bool (a copy)."""
        return self._active.copy()

    # -- planar state --------------------------------------------------------------------------
    def _planar(self) -> tuple[np.ndarray, np.ndarray]:
        """Normalised planar positions and velocities [N, 2] of the current physics state."""
        s, cfg = self._world.states, self.config
        return s.pos[:, :2] / cfg.arena_side_m, s.vel[:, :2] / cfg.mps_per_unit

    def _adjacency(self, pos: np.ndarray) -> np.ndarray:
        if self._graph.dynamic:
            return self._graph.from_positions(pos, self._active)
        return graphs.restrict_to_active(self._static_adjacency, self._active)

    def _require_episode(self) -> None:
        if not self._episode_ready:
            raise RuntimeError("SwarmEngine.reset(episode_seed) must be called first")

    def observe(self) -> EngineView:
        """The current frame: observations, active set, graph and locally sensed neighbour states."""
        self._require_episode()
        pos, vel = self._planar()
        task_vec = self._task.task_vectors(pos, self._targets)  # [N, 2]
        adjacency = self._adjacency(pos)  # [N, N]
        neighbors = [np.flatnonzero(row).astype(np.int64) for row in adjacency]
        rel_pos = [(pos[ids] - pos[i]).astype(np.float32) for i, ids in enumerate(neighbors)]  # [k_i, 2]
        rel_vel = [(vel[ids] - vel[i]).astype(np.float32) for i, ids in enumerate(neighbors)]  # [k_i, 2]
        # Separation uses the nearest sensed robots, exactly as in the point-mass episodes.
        sensed, sensed_mask = nearest_active(pos, self._active, N_SENSED)  # [N, M, 2], [N, M]
        return EngineView(self.model_step, self.sim_time, build_observation(pos, vel, task_vec, self._active),
                          self._active.copy(), adjacency, neighbors, rel_pos, rel_vel,
                          sensed.astype(np.float32), sensed_mask)

    def collective(self) -> tuple[np.ndarray, float]:
        """The 10 collective quantities [10] float32 and the utility of the current planar state."""
        self._require_episode()
        pos, vel = self._planar()
        q = collective_state(pos, vel, self._active, self._task.task_vectors(pos, self._targets), self.config.task)
        return q, float(utility(q))

    # -- commands ------------------------------------------------------------------------------
    def apply(self, commands) -> None:
        """Set per-robot normalised planar accelerations and the velocity set-points they imply.

        v_sp = v_t + (a + wall term) * model_dt, with v_t the velocity of the current model step's
        frame (the last boundary), clipped to ``v_max``.

        ``commands``: ndarray [N, 2], or a Mapping {robot: (ax, ay) | None}, or a Sequence of N
        entries (ax, ay) | None. None or missing -> that robot keeps its previous acceleration.
        Commands of inactive robots are ignored. Bad shape / id / non-finite -> ValueError.
        """
        self._require_episode()
        cfg, n = self.config, self.config.n_robots
        if isinstance(commands, np.ndarray):
            if commands.shape != (n, 2):
                raise ValueError(f"command array must have shape ({n}, 2), got {commands.shape}")
            items = enumerate(commands)
        elif isinstance(commands, Mapping):
            items = commands.items()
        elif isinstance(commands, Sequence):
            if len(commands) != n:
                raise ValueError(f"command sequence must have {n} entries, got {len(commands)}")
            items = enumerate(commands)
        else:
            raise ValueError(f"commands must be an array, mapping or sequence, got {type(commands).__name__}")
        accel = self._accel.copy()
        for robot, cmd in items:
            if not (isinstance(robot, (int, np.integer)) and 0 <= robot < n):
                raise ValueError(f"command for unknown robot {robot!r}")
            if cmd is None:
                continue
            vec = np.asarray(cmd, dtype=np.float64)
            if vec.shape != (2,) or not np.all(np.isfinite(vec)):
                raise ValueError(f"command of robot {robot} must be 2 finite numbers, got {cmd!r}")
            accel[robot] = vec
        self._accel = np.where(self._active[:, None], accel, 0.0)  # [N, 2]
        # Anchor at the frame the robots observed: applying at every control tick of a step then
        # gives the point-mass update v_{t+1} = v_t + a dt with the newest a, not a compounding one.
        pos, vel = self._frame_pos, self._frame_vel
        total = self._accel + (arena_containment_acceleration(pos) if cfg.walls else 0.0)  # [N, 2]
        v_sp = vel + total * cfg.model_dt  # [N, 2] normalised
        speed = np.linalg.norm(v_sp, axis=1, keepdims=True)
        v_sp *= np.minimum(1.0, cfg.v_max / np.maximum(speed, 1e-12))
        self._v_sp[:, :2] = v_sp * cfg.mps_per_unit

    def deactivate(self, robot: int) -> None:
        """Robot ``robot`` died: inactive from now on; its drone descends, lands and stops its motors."""
        self._require_episode()
        if not (isinstance(robot, (int, np.integer)) and 0 <= robot < self.config.n_robots):
            raise ValueError(f"unknown robot {robot!r}")
        if self._active[robot]:
            self._active[robot] = False
            self._accel[robot] = 0.0
            self._v_sp[robot] = 0.0
            self._pos_sp[robot] = self._world.states.pos[robot]
            self._land_z[robot] = self._world.states.pos[robot, 2]

    # -- clocks --------------------------------------------------------------------------------
    def advance_control_tick(self) -> None:
        """One position/velocity-loop update, then ``physics_hz / control_hz`` physics steps (each with
        an attitude-loop update)."""
        self._require_episode()
        cfg, s = self.config, self._world.states
        dt = 1.0 / cfg.control_hz
        dead = ~self._active
        # Live drones track v_sp in the DSL's velocity mode (position set-point = own position) plus
        # a weak integral of the velocity error fed through the position channel, which removes the
        # steady lag that rotor drag leaves without overshooting (a leashed integral: no wind-up).
        self._vel_err_int += (self._v_sp[:, :2] - s.vel[:, :2]) * dt  # [N, 2], m
        self._vel_err_int *= np.minimum(1.0, VEL_INTEGRAL_LEASH_M / np.maximum(
            np.linalg.norm(self._vel_err_int, axis=1, keepdims=True), 1e-12))
        self._pos_sp[:, :2] = np.where(dead[:, None], self._pos_sp[:, :2],
                                       s.pos[:, :2] + VEL_INTEGRAL_SHARE * self._vel_err_int)
        self._land_z[dead] = np.maximum(0.0, self._land_z[dead] - cfg.landing_speed_mps * dt)
        self._pos_sp[:, 2] = np.where(dead, self._land_z, cfg.altitude_m)
        thrust_pwm, target_r = self._pid.position_control(s.pos, s.rotation, s.vel, self._pos_sp, self._v_sp)
        landed = dead & (self._land_z <= 0.0) & (s.pos[:, 2] < LANDED_ALTITUDE_M)  # [N]
        physics_dt = 1.0 / cfg.physics_hz
        for _ in range(cfg.physics_steps_per_tick):
            # The attitude loop runs at the physics rate (see physics_server/crazyflie/control.py).
            rotation = self._world.states.rotation  # [N, 3, 3]
            rpm = self._pid.attitude_control(rotation, thrust_pwm, target_r, physics_dt)  # [N, 4]
            rpm[landed] = 0.0
            self._world.step(rpm)
        self._tick += 1
        if self._tick % cfg.ticks_per_model_step == 0:
            self._append_frame()

    def advance_model_step(self) -> None:
        """Advance to the next model-step boundary (4 control ticks from a boundary) and record it."""
        self._require_episode()
        self.advance_control_tick()
        while self._tick % self.config.ticks_per_model_step:
            self.advance_control_tick()

    # -- record --------------------------------------------------------------------------------
    def _append_frame(self) -> None:
        pos, vel = self._planar()
        self._frame_pos, self._frame_vel = pos, vel  # [N, 2] each, the anchor of apply()
        task_vec = np.where(self._active[:, None], self._task.task_vectors(pos, self._targets), 0.0)  # [N, 2]
        q, u = self.collective()
        self._frames.append({
            "positions": pos.astype(np.float32), "velocities": vel.astype(np.float32),
            "altitude_m": self._world.states.pos[:, 2].astype(np.float32),
            "commands": (self._accel if self._frames else np.zeros_like(self._accel)).astype(np.float32),
            "active": self._active.copy(), "adjacency": self._adjacency(pos),
            "task_vectors": task_vec.astype(np.float32), "quantities": q.astype(np.float32),
            "utility": np.float32(u),
        })

    @property
    def record(self) -> EngineRecord:
        """The episode so far, one frame per model step (numpy arrays, see ``EngineRecord``)."""
        self._require_episode()
        stacked = {name: np.stack([f[name] for f in self._frames])
                   for name in RECORD_FIELDS if name != "targets"}
        return EngineRecord(targets=self._targets.astype(np.float32), **stacked)

    # -- lifetime ------------------------------------------------------------------------------
    def close(self) -> None:
        """Disconnect the PyBullet client."""
        self._world.close()

    def __enter__(self) -> "SwarmEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
