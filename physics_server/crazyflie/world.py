"""PyBullet world of cf2x drones: rotor forces, drag, and batched state reads.

Each physics step costs, per drone, the two unavoidable state reads (pose, velocity) and exactly
two force calls (one world-frame force at the centre of mass = total thrust + drag, one world-frame
torque = rotor moments); everything between them is one numpy pass over all drones. Every PyBullet
call names its ``physicsClientId``, so several worlds can live in one process.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from physics_server.crazyflie import params as cf
from physics_server.crazyflie.control import quat_to_matrix


@dataclass
class DroneStates:
    """Kinematic state of all drones, world frame: pos/vel/ang_vel ``[N, 3]``, quat ``[N, 4]`` (x,y,z,w),
    rotation ``[N, 3, 3]`` (body -> world, computed once per read for the forces and the controller)."""

    pos: np.ndarray
    quat: np.ndarray
    vel: np.ndarray
    ang_vel: np.ndarray
    rotation: np.ndarray


# Body torque per unit rotor thrust: roll = r_y F, pitch = -r_x F, yaw = spin * (KM / KF) F.
ROTOR_MOMENTS = np.column_stack([cf.ROTOR_XY[:, 1], -cf.ROTOR_XY[:, 0], cf.ROTOR_SPIN * (cf.KM / cf.KF)])  # [4, 3]


def rotor_wrench(rpm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Collective thrust ``[N]`` (N) and body-frame torque ``[N, 3]`` (N m) of rotor speeds ``[N, 4]`` (RPM)."""
    forces = cf.KF * rpm * rpm  # [N, 4], thrust per rotor along body z
    return forces.sum(axis=1), forces @ ROTOR_MOMENTS


def drag_body(vel_body: np.ndarray, rpm: np.ndarray) -> np.ndarray:
    """Linear rotor drag in the body frame ``[N, 3]`` of body-frame velocities ``[N, 3]``.

    F_body = -DRAG_COEFF * (sum of rotor speeds in rad/s) * v_body (Foerster 2015): proportional to
    the velocity, opposing it, and scaled by how fast the rotors spin.
    """
    omega_sum = rpm.sum(axis=1) * (2.0 * np.pi / 60.0)  # [N], rad/s
    return -cf.DRAG_COEFF * omega_sum[:, None] * vel_body  # [N, 3]


def drag_force(rotation: np.ndarray, vel: np.ndarray, rpm: np.ndarray) -> np.ndarray:
    """Linear rotor drag in the world frame ``[N, 3]`` (see ``drag_body``).

    Args:
        rotation: body -> world rotation matrices ``[N, 3, 3]``.
        vel: world velocity ``[N, 3]``.
        rpm: rotor speeds ``[N, 4]``.
    """
    vel_body = np.einsum("nji,nj->ni", rotation, vel)  # [N, 3], R^T v
    return np.einsum("nij,nj->ni", rotation, drag_body(vel_body, rpm))  # [N, 3]


class CrazyflieWorld:
    """A PyBullet client holding a ground plane and ``n_drones`` cf2x bodies.

    Args:
        n_drones: number of drones.
        physics_hz: physics rate (one ``stepSimulation`` per ``1 / physics_hz`` s).
        gui: open a PyBullet window instead of the headless DIRECT client.
        drag: apply rotor drag.
    """

    def __init__(self, n_drones: int, physics_hz: int, *, gui: bool = False, drag: bool = True) -> None:
        if n_drones < 1:
            raise ValueError(f"n_drones must be >= 1, got {n_drones}")
        self.n_drones = n_drones
        self.physics_hz = physics_hz
        self.drag = drag
        self.client = p.connect(p.GUI if gui else p.DIRECT)
        if self.client < 0:
            raise RuntimeError("could not connect to PyBullet")
        self.drone_ids: list[int] = []
        self.states = DroneStates(np.zeros((n_drones, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (n_drones, 1)),
                                  np.zeros((n_drones, 3)), np.zeros((n_drones, 3)),
                                  np.tile(np.eye(3), (n_drones, 1, 1)))

    def reset(self, positions: np.ndarray) -> DroneStates:
        """Rebuild the world from scratch with drones at rest at ``positions`` ``[N, 3]`` (m).

        A full ``resetSimulation`` (rather than moving the old bodies) keeps PyBullet's internal
        caches identical between episodes, which is what makes runs repeatable.
        """
        cid = self.client
        p.resetSimulation(physicsClientId=cid)
        p.setPhysicsEngineParameter(fixedTimeStep=1.0 / self.physics_hz, deterministicOverlappingPairs=1,
                                    physicsClientId=cid)
        p.setGravity(0.0, 0.0, -cf.GRAVITY, physicsClientId=cid)
        plane_shape = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=plane_shape, physicsClientId=cid)
        self.drone_ids = []
        for xyz in np.asarray(positions, dtype=float).tolist():
            body = p.loadURDF(str(cf.URDF_PATH), xyz, [0.0, 0.0, 0.0, 1.0],
                              flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
            # Drag is modelled explicitly; PyBullet's default velocity damping would add a second one.
            p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=cid)
            self.drone_ids.append(body)
        return self.read_states()

    def read_states(self) -> DroneStates:
        """Read pose and velocity of every drone (two PyBullet calls per drone) into ``self.states``."""
        cid = self.client
        # Two PyBullet calls per drone (unavoidable), then one flat row per drone and a single
        # np.array call for all of them.
        get_pose, get_vel = p.getBasePositionAndOrientation, p.getBaseVelocity
        poses = [get_pose(b, physicsClientId=cid) for b in self.drone_ids]
        vels = [get_vel(b, physicsClientId=cid) for b in self.drone_ids]
        flat = np.array([pq[0] + pq[1] + v[0] + v[1] for pq, v in zip(poses, vels)])  # [N, 13]
        quat = flat[:, 3:7]  # [N, 4]
        self.states = DroneStates(pos=flat[:, :3], quat=quat, vel=flat[:, 7:10], ang_vel=flat[:, 10:],
                                  rotation=quat_to_matrix(quat))
        return self.states

    def step(self, rpm: np.ndarray) -> DroneStates:
        """Apply rotor speeds ``[N, 4]`` (RPM) for one physics step and return the new states."""
        cid = self.client
        s = self.states
        rotation = s.rotation  # [N, 3, 3]
        thrust, torque_body = rotor_wrench(rpm)  # [N], [N, 3]
        wrench_body = np.empty((self.n_drones, 2, 3))  # [N, (force, torque), 3]
        wrench_body[:, 0] = drag_body(np.einsum("nji,nj->ni", rotation, s.vel), rpm) if self.drag else 0.0
        wrench_body[:, 0, 2] += thrust  # thrust along body z
        wrench_body[:, 1] = torque_body
        wrench = wrench_body @ np.swapaxes(rotation, 1, 2)  # [N, 2, 3], world frame (rows R w)
        force, torque = wrench[:, 0], wrench[:, 1]
        apply_force, apply_torque, world_frame = p.applyExternalForce, p.applyExternalTorque, p.WORLD_FRAME
        for body, f, pos, tau in zip(self.drone_ids, force.tolist(), s.pos.tolist(), torque.tolist()):
            # At the centre of mass, so the force adds no moment of its own.
            apply_force(body, -1, f, pos, world_frame, physicsClientId=cid)
            apply_torque(body, -1, tau, world_frame, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
        return self.read_states()

    def dynamics_info(self, drone: int = 0) -> tuple:
        """PyBullet's ``getDynamicsInfo`` of one drone's base (mass, friction, local inertia, ...)."""
        return p.getDynamicsInfo(self.drone_ids[drone], -1, physicsClientId=self.client)

    def close(self) -> None:
        """Disconnect the PyBullet client (idempotent)."""
        if self.client >= 0:
            p.disconnect(physicsClientId=self.client)
            self.client = -1
