"""Speed of the bare physics engine (no bus) against a per-drone Python controller loop.

Prints simulated seconds per wall-clock second (x real time) of

- ``engine``: ``physics_server.server.SwarmEngine`` (controller, drag and force maths vectorised over
  all drones; per drone and physics step only the two state reads and two force calls), and
- ``per-drone``: a gym-pybullet-drones style loop over the same world: one ``PerDroneDSLPID``
  object per drone, called drone by drone at 40 Hz (both loops, as gym's DSLPIDControl does), and
  rotor forces and drag computed drone by drone in Python at every 240 Hz physics step,

at N = 16 and N = 108, medians over repeats, and their ratio. Both make the same PyBullet calls per
drone and physics step (two state reads, one force, one torque; the baseline also calls PyBullet's
getMatrixFromQuaternion helper, as gym does). The engine does strictly more
controller work (its attitude loop runs at 240 Hz), so the ratio is a conservative figure.
Targets (checked by the runtime benchmark, printed here for reference): >= 3x real time at N = 16
and >= 1x at N = 108.

    python benchmarks/bench_physics.py [--sizes 16 108] [--seconds 2.0] [--repeats 3] [--seed 0]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
import pybullet as p

from physics_server.crazyflie import params as cf
from physics_server.crazyflie.control import PerDroneDSLPID
from physics_server.crazyflie.world import CrazyflieWorld
from physics_server.server import EngineConfig, SwarmEngine, spread_layout

TARGETS = {16: 3.0, 108: 1.0}


class Clock:
    """Wall and process-CPU stopwatch: sim seconds per wall second and per CPU second.

    The CPU figure is what the loop would reach on an idle core; the wall figure is what it reached
    on this (possibly shared) machine.
    """

    def __enter__(self) -> "Clock":
        self.wall0, self.cpu0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc) -> None:
        self.wall = time.perf_counter() - self.wall0
        self.cpu = time.process_time() - self.cpu0

    def speeds(self, sim_seconds: float) -> tuple[float, float]:
        """(x real time by wall clock, x real time per CPU second)."""
        return sim_seconds / self.wall, sim_seconds / max(self.cpu, 1e-9)


def time_engine(n: int, sim_seconds: float, seed: int) -> tuple[float, float]:
    """x real time (wall, CPU) of the engine flying a swarm under fixed random planar commands."""
    rng = np.random.default_rng(seed)
    with SwarmEngine(EngineConfig(n_robots=n, seed=seed)) as engine:
        engine.reset(0)
        steps = max(1, round(sim_seconds / engine.config.model_dt))
        commands = rng.uniform(-1.0, 1.0, size=(steps, n, 2))  # [S, N, 2] normalised accelerations
        with Clock() as clock:
            for k in range(steps):
                engine.apply(commands[k])
                engine.advance_model_step()
        return clock.speeds(engine.sim_time)


def time_per_drone_loop(n: int, sim_seconds: float, seed: int) -> tuple[float, float]:
    """x real time of the gym-style per-drone Python loop (same world, rates and PyBullet calls)."""
    rng = np.random.default_rng(seed)
    physics_hz, control_hz = 240, 40
    world = CrazyflieWorld(n, physics_hz)
    try:
        xy = spread_layout(n, "flocking", rng) * 10.0  # metres
        world.reset(np.column_stack([xy, np.ones(n)]))
        cid, ids = world.client, world.drone_ids
        pids = [PerDroneDSLPID(1.0 / control_hz) for _ in range(n)]
        v_sp = np.column_stack([rng.uniform(-0.3, 0.3, size=(n, 2)), np.zeros(n)])  # [N, 3] m/s
        rpms = [np.zeros(4)] * n
        steps = max(1, round(sim_seconds * physics_hz))
        per_tick = physics_hz // control_hz
        with Clock() as clock:
            for step in range(steps):
                for i, body in enumerate(ids):
                    pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=cid)
                    vel, _ = p.getBaseVelocity(body, physicsClientId=cid)
                    pos, quat, vel = np.array(pos), np.array(quat), np.array(vel)
                    if step % per_tick == 0:
                        target_pos = np.array([pos[0], pos[1], 1.0])
                        rpms[i] = pids[i].compute(pos, quat, vel, target_pos, v_sp[i])
                    rpm = rpms[i]
                    rotation = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
                    forces = cf.KF * rpm**2
                    omega_sum = rpm.sum() * 2 * np.pi / 60
                    drag = rotation @ (-cf.DRAG_COEFF * omega_sum * (rotation.T @ vel))
                    force = rotation[:, 2] * forces.sum() + drag
                    torque_body = np.array([forces @ cf.ROTOR_XY[:, 1], -(forces @ cf.ROTOR_XY[:, 0]),
                                            (cf.KM * rpm**2) @ cf.ROTOR_SPIN])
                    p.applyExternalForce(body, -1, force.tolist(), pos.tolist(), p.WORLD_FRAME, physicsClientId=cid)
                    p.applyExternalTorque(body, -1, (rotation @ torque_body).tolist(), p.WORLD_FRAME,
                                          physicsClientId=cid)
                p.stepSimulation(physicsClientId=cid)
        return clock.speeds(steps / physics_hz)
    finally:
        world.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[16, 108])
    parser.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per timed run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.seconds <= 0 or min(args.sizes) < 5:
        parser.error("need --repeats >= 1, --seconds > 0 and sizes >= 5")
    print(f"bare physics engine, x real time (sim s / wall s; in brackets sim s / CPU s), median of "
          f"{args.repeats}, {args.seconds:g} s simulated per run; 240 Hz physics, 40 Hz control")
    print(f"{'N':>5} {'engine':>17} {'per-drone':>17} {'ratio':>7}  target (wall)")
    for n in args.sizes:
        engine = [time_engine(n, args.seconds, args.seed + r) for r in range(args.repeats)]
        baseline = [time_per_drone_loop(n, args.seconds, args.seed + r) for r in range(args.repeats)]
        eng_wall, eng_cpu = (statistics.median(x) for x in zip(*engine))
        base_wall, base_cpu = (statistics.median(x) for x in zip(*baseline))
        target = TARGETS.get(n)
        verdict = "" if target is None else f">= {target:g}x: {'met' if eng_wall >= target else 'NOT met'}"
        print(f"{n:>5} {eng_wall:>7.2f}x ({eng_cpu:5.2f}x) {base_wall:>7.2f}x ({base_cpu:5.2f}x) "
              f"{eng_wall / base_wall:>6.2f}x  {verdict}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
