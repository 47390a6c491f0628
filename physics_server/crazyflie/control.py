"""DSL-style cascaded PID for the cf2x, vectorised over all drones.

This is the controller of gym-pybullet-drones' ``DSLPIDControl`` with the same gains, written once
over arrays ``[N, ...]`` so that 108 drones cost one numpy pass instead of 108 Python calls.
Outer loop (``position_control``): position/velocity error -> desired thrust vector (world frame)
-> collective thrust and desired attitude. Inner loop (``attitude_control``): attitude error on
SO(3) and Euler-rate error -> torque commands -> PWM mix -> rotor RPM. ``compute`` runs both at the
control rate, as DSL does; the world engine runs the outer loop at 40 Hz and the inner loop at every
physics step (240 Hz), like the Crazyflie firmware's faster attitude loop, because with these gains
the attitude loop limit-cycles when it is closed at 40 Hz (it is clean from about 80 Hz).
``PerDroneDSLPID`` is the literal one-drone version; the tests check both agree and
``benchmarks/bench_physics.py`` uses it as the per-drone baseline.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from physics_server.crazyflie import params as cf


# Index pairs that read the vee map of a skew part: vee(M - M^T) = M[VEE_A] - M[VEE_B].
_VEE_A = (np.array([2, 0, 1]), np.array([1, 2, 0]))
_VEE_B = (np.array([1, 2, 0]), np.array([2, 0, 1]))
_POS_INT_HI = np.array([cf.POS_INTEGRAL_CLIP_XY, cf.POS_INTEGRAL_CLIP_XY, cf.POS_INTEGRAL_CLIP_Z])
_ATT_INT_HI = np.array([cf.ATT_INTEGRAL_CLIP_XY, cf.ATT_INTEGRAL_CLIP_XY, cf.ATT_INTEGRAL_CLIP_Z])


def _quat_matrix_coefficients() -> np.ndarray:
    """T [16, 9] with R.flat = (q q^T).flat @ T / |q|^2 for a quaternion q = (x, y, z, w).

    Every entry of the rotation matrix is a quadratic form of q (homogeneous form, so it holds for
    unnormalised q after dividing by |q|^2).
    """
    x, y, z, w = range(4)
    terms = {  # R_ij -> [(coefficient, a, b)] meaning coefficient * q_a * q_b
        (0, 0): [(1, w, w), (1, x, x), (-1, y, y), (-1, z, z)],
        (0, 1): [(2, x, y), (-2, w, z)], (0, 2): [(2, x, z), (2, w, y)],
        (1, 0): [(2, x, y), (2, w, z)], (1, 1): [(1, w, w), (-1, x, x), (1, y, y), (-1, z, z)],
        (1, 2): [(2, y, z), (-2, w, x)], (2, 0): [(2, x, z), (-2, w, y)],
        (2, 1): [(2, y, z), (2, w, x)], (2, 2): [(1, w, w), (-1, x, x), (-1, y, y), (1, z, z)],
    }
    coeff = np.zeros((4, 4, 3, 3))
    for (i, j), quads in terms.items():
        for c, a, b in quads:
            coeff[a, b, i, j] += c / 2.0  # split evenly over q_a q_b and q_b q_a
            coeff[b, a, i, j] += c / 2.0
    return coeff.reshape(16, 9)


_QUAT_TO_MATRIX = _quat_matrix_coefficients()  # [16, 9]


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[N, 3, 3]`` (body -> world) of quaternions ``[N, 4]`` (x, y, z, w).

    One outer product and one matmul with a fixed coefficient table, because it runs at every
    physics step for every drone and scipy's ``Rotation`` costs ~0.1 ms per construction; tests
    check it against scipy.
    """
    n = quat.shape[0]
    outer = (quat[:, :, None] * quat[:, None, :]).reshape(n, 16)  # [N, 16]
    rot = outer @ _QUAT_TO_MATRIX  # [N, 9]
    rot /= outer[:, ::5].sum(axis=1, keepdims=True)  # diagonal of q q^T = |q|^2
    return rot.reshape(n, 3, 3)


def matrix_to_rpy(rotation: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw ``[N, 3]`` (extrinsic x-y-z, as ``p.getEulerFromQuaternion``) of ``[N, 3, 3]``."""
    rpy = np.empty((rotation.shape[0], 3))
    rpy[:, 0] = np.arctan2(rotation[:, 2, 1], rotation[:, 2, 2])
    rpy[:, 1] = np.arcsin(np.clip(-rotation[:, 2, 0], -1.0, 1.0))
    rpy[:, 2] = np.arctan2(rotation[:, 1, 0], rotation[:, 0, 0])
    return rpy


class VectorDSLPID:
    """Cascaded PID state and update for ``n_drones`` drones at one control rate.

    Args:
        n_drones: number of drones controlled together.
        control_dt: seconds between two ``compute`` calls (1 / control_hz).
    """

    def __init__(self, n_drones: int, control_dt: float) -> None:
        if n_drones < 1 or not control_dt > 0.0:
            raise ValueError(f"need n_drones >= 1 and control_dt > 0, got {n_drones}, {control_dt}")
        self.n_drones = n_drones
        self.control_dt = float(control_dt)
        self.integral_pos_e = np.zeros((n_drones, 3))  # [N, 3]
        self.integral_rpy_e = np.zeros((n_drones, 3))  # [N, 3]
        self.last_rpy = np.zeros((n_drones, 3))  # [N, 3]

    def reset(self) -> None:
        """Clear the integrators and the previous attitude of every drone."""
        self.integral_pos_e[:] = 0.0
        self.integral_rpy_e[:] = 0.0
        self.last_rpy[:] = 0.0

    def compute(
        self,
        pos: np.ndarray,
        quat: np.ndarray,
        vel: np.ndarray,
        target_pos: np.ndarray,
        target_vel: np.ndarray,
        target_yaw: np.ndarray | float = 0.0,
    ) -> np.ndarray:
        """One full DSL update (both loops at ``control_dt``) for all drones.

        Args:
            pos, vel: world position and velocity ``[N, 3]`` (m, m/s).
            quat: orientation quaternions ``[N, 4]`` in PyBullet order (x, y, z, w).
            target_pos, target_vel: set-points ``[N, 3]``.
            target_yaw: desired yaw (rad), scalar or ``[N]``.

        Returns:
            Rotor speeds ``[N, 4]`` in RPM.
        """
        rotation = quat_to_matrix(quat)  # [N, 3, 3]
        thrust_pwm, target_r = self.position_control(pos, rotation, vel, target_pos, target_vel, target_yaw)
        return self.attitude_control(rotation, thrust_pwm, target_r, self.control_dt)

    def position_control(self, pos, rotation, vel, target_pos, target_vel, target_yaw=0.0):
        """Outer loop at ``control_dt`` from the body->world ``rotation`` ``[N, 3, 3]`` ->
        (thrust PWM ``[N]``, desired body->world rotation ``[N, 3, 3]``)."""
        dt = self.control_dt
        cur_z = rotation[:, :, 2]  # [N, 3], body z in the world
        pos_e = target_pos - pos  # [N, 3]
        vel_e = target_vel - vel  # [N, 3]
        self.integral_pos_e += pos_e * dt
        np.clip(self.integral_pos_e, -_POS_INT_HI, _POS_INT_HI, out=self.integral_pos_e)
        target_thrust = cf.P_FOR * pos_e + cf.I_FOR * self.integral_pos_e + cf.D_FOR * vel_e  # [N, 3]
        target_thrust[:, 2] += cf.GRAVITY * cf.MASS
        scalar_thrust = np.maximum(0.0, np.einsum("ni,ni->n", target_thrust, cur_z))  # [N]
        thrust_pwm = (np.sqrt(scalar_thrust / (4.0 * cf.KF)) - cf.PWM2RPM_CONST) / cf.PWM2RPM_SCALE  # [N]
        # Desired attitude: body z along the thrust vector, body x as close to the yaw heading as possible.
        z_ax = target_thrust / np.linalg.norm(target_thrust, axis=1, keepdims=True)  # [N, 3]
        yaw = np.broadcast_to(np.asarray(target_yaw, dtype=float), (self.n_drones,))
        x_c = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)  # [N, 3]
        y_ax = np.cross(z_ax, x_c)
        y_ax /= np.linalg.norm(y_ax, axis=1, keepdims=True)
        x_ax = np.cross(y_ax, z_ax)
        return thrust_pwm, np.stack([x_ax, y_ax, z_ax], axis=2)  # [N], [N, 3, 3] (columns = body axes)

    def attitude_control(self, rotation: np.ndarray, thrust_pwm: np.ndarray, target_r: np.ndarray,
                         dt: float) -> np.ndarray:
        """Inner loop over ``dt`` s from the body->world ``rotation`` ``[N, 3, 3]``: attitude error on
        SO(3) + Euler-rate damping -> rotor RPM ``[N, 4]``."""
        # vee(Rt^T R - R^T Rt): Rt^T R minus its own transpose.
        att = np.matmul(np.swapaxes(target_r, 1, 2), rotation)  # [N, 3, 3]
        rot_e = att[:, _VEE_A[0], _VEE_A[1]] - att[:, _VEE_B[0], _VEE_B[1]]  # [N, 3]
        cur_rpy = matrix_to_rpy(rotation)  # [N, 3], same convention as p.getEulerFromQuaternion
        rpy_rates_e = (self.last_rpy - cur_rpy) / dt  # target body rates are zero
        self.last_rpy = cur_rpy
        self.integral_rpy_e -= rot_e * dt
        np.clip(self.integral_rpy_e, -_ATT_INT_HI, _ATT_INT_HI, out=self.integral_rpy_e)
        torques = cf.D_TOR * rpy_rates_e - cf.P_TOR * rot_e + cf.I_TOR * self.integral_rpy_e  # [N, 3]
        np.clip(torques, -cf.TORQUE_CMD_CLIP, cf.TORQUE_CMD_CLIP, out=torques)
        pwm = torques @ cf.MIXER.T  # [N, 4]
        pwm += thrust_pwm[:, None]
        np.clip(pwm, cf.MIN_PWM, cf.MAX_PWM, out=pwm)
        return cf.PWM2RPM_SCALE * pwm + cf.PWM2RPM_CONST  # [N, 4]


class PerDroneDSLPID:
    """The same controller for one drone, written the per-drone way (scalar Python + scipy per call).

    Kept as the reference the vectorised controller is tested against and as the baseline of
    ``benchmarks/bench_physics.py`` (the shape of gym-pybullet-drones' per-drone loop).
    """

    def __init__(self, control_dt: float) -> None:
        self.control_dt = float(control_dt)
        self.reset()

    def reset(self) -> None:
        """Clear the integrators and the previous attitude."""
        self.integral_pos_e = np.zeros(3)
        self.integral_rpy_e = np.zeros(3)
        self.last_rpy = np.zeros(3)

    def compute(self, pos, quat, vel, target_pos, target_vel, target_yaw: float = 0.0) -> np.ndarray:
        """One full update of one drone (arrays ``[3]``, quaternion ``[4]`` x,y,z,w) -> RPM ``[4]``."""
        thrust, target_rotation = self.position_control(pos, quat, vel, target_pos, target_vel, target_yaw)
        return self.attitude_control(quat, thrust, target_rotation, self.control_dt)

    def position_control(self, pos, quat, vel, target_pos, target_vel, target_yaw: float = 0.0):
        """Outer loop of one drone -> (thrust PWM, desired rotation ``[3, 3]``)."""
        dt = self.control_dt
        cur_rotation = Rotation.from_quat(quat).as_matrix()
        pos_e = np.asarray(target_pos) - np.asarray(pos)
        vel_e = np.asarray(target_vel) - np.asarray(vel)
        self.integral_pos_e = self.integral_pos_e + pos_e * dt
        self.integral_pos_e = np.clip(self.integral_pos_e, -cf.POS_INTEGRAL_CLIP_XY, cf.POS_INTEGRAL_CLIP_XY)
        self.integral_pos_e[2] = np.clip(self.integral_pos_e[2], -cf.POS_INTEGRAL_CLIP_Z, cf.POS_INTEGRAL_CLIP_Z)
        target_thrust = (cf.P_FOR * pos_e + cf.I_FOR * self.integral_pos_e + cf.D_FOR * vel_e
                         + np.array([0.0, 0.0, cf.GRAVITY * cf.MASS]))
        scalar_thrust = max(0.0, float(np.dot(target_thrust, cur_rotation[:, 2])))
        thrust = (np.sqrt(scalar_thrust / (4 * cf.KF)) - cf.PWM2RPM_CONST) / cf.PWM2RPM_SCALE
        target_z_ax = target_thrust / np.linalg.norm(target_thrust)
        target_x_c = np.array([np.cos(target_yaw), np.sin(target_yaw), 0.0])
        target_y_ax = np.cross(target_z_ax, target_x_c) / np.linalg.norm(np.cross(target_z_ax, target_x_c))
        target_x_ax = np.cross(target_y_ax, target_z_ax)
        target_rotation = np.vstack([target_x_ax, target_y_ax, target_z_ax]).transpose()
        # DSL goes through Euler angles and back before the attitude loop.
        target_euler = Rotation.from_matrix(target_rotation).as_euler("XYZ")
        return thrust, Rotation.from_euler("XYZ", target_euler).as_matrix()

    def attitude_control(self, quat, thrust: float, target_rotation: np.ndarray, dt: float) -> np.ndarray:
        """Inner loop of one drone over ``dt`` s -> RPM ``[4]``."""
        cur_rotation = Rotation.from_quat(quat).as_matrix()
        cur_rpy = Rotation.from_quat(quat).as_euler("xyz")
        rot_matrix_e = target_rotation.transpose() @ cur_rotation - cur_rotation.transpose() @ target_rotation
        rot_e = np.array([rot_matrix_e[2, 1], rot_matrix_e[0, 2], rot_matrix_e[1, 0]])
        rpy_rates_e = np.zeros(3) - (cur_rpy - self.last_rpy) / dt
        self.last_rpy = cur_rpy
        self.integral_rpy_e = self.integral_rpy_e - rot_e * dt
        self.integral_rpy_e = np.clip(self.integral_rpy_e, -cf.ATT_INTEGRAL_CLIP_Z, cf.ATT_INTEGRAL_CLIP_Z)
        self.integral_rpy_e[0:2] = np.clip(self.integral_rpy_e[0:2], -cf.ATT_INTEGRAL_CLIP_XY, cf.ATT_INTEGRAL_CLIP_XY)
        target_torques = -cf.P_TOR * rot_e + cf.D_TOR * rpy_rates_e + cf.I_TOR * self.integral_rpy_e
        target_torques = np.clip(target_torques, -cf.TORQUE_CMD_CLIP, cf.TORQUE_CMD_CLIP)
        pwm = thrust + np.dot(cf.MIXER, target_torques)
        pwm = np.clip(pwm, cf.MIN_PWM, cf.MAX_PWM)
        return cf.PWM2RPM_SCALE * pwm + cf.PWM2RPM_CONST
