"""Published Crazyflie 2.x (cf2x, "X" configuration) figures used by the URDF and the controller.

Sources: Bitcraze Crazyflie 2.x data sheet (mass, arm length), J. Foerster, "System Identification of
the Crazyflie 2.0 Nano Quadrocopter" (ETH 2015: inertia, thrust/torque coefficients, drag), and the
DSL (UTIAS) PID gains that gym-pybullet-drones ships for this airframe. The values are written here
once; ``cf2x.urdf`` repeats the physical ones and a test checks that PyBullet reads them back.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

URDF_PATH = Path(__file__).with_name("cf2x.urdf")

GRAVITY = 9.8  # m/s^2
MASS = 0.027  # kg
ARM = 0.0397  # m, centre to rotor
IXX = 1.4e-5  # kg m^2
IYY = 1.4e-5
IZZ = 2.17e-5
KF = 3.16e-10  # N / rpm^2, thrust per rotor = KF * rpm^2
KM = 7.94e-12  # N m / rpm^2, reaction torque per rotor = KM * rpm^2
THRUST2WEIGHT = 2.25
COLLISION_RADIUS = 0.06  # m, collision cylinder (covers the propeller disks)
COLLISION_HEIGHT = 0.025  # m

# Linear rotor drag (Foerster 2015): F = -DRAG_COEFF * (sum of rotor speeds in rad/s) * v_body.
DRAG_COEFF = np.array([9.1785e-7, 9.1785e-7, 10.311e-7])  # [3], per axis in the body frame

HOVER_RPM = float(np.sqrt(GRAVITY * MASS / (4.0 * KF)))
MAX_RPM = float(np.sqrt(THRUST2WEIGHT * GRAVITY * MASS / (4.0 * KF)))

# Rotor layout of the X frame (body x forward, y left, z up); rotor k sits at ROTOR_XY[k] and spins
# with ROTOR_SPIN[k] (+1 counter-clockwise seen from above). Same numbering as the DSL mixer.
ROTOR_XY = ARM / np.sqrt(2.0) * np.array([[1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]])  # [4, 2]
ROTOR_SPIN = np.array([-1.0, 1.0, -1.0, 1.0])  # [4]

# DSL cascaded PID (position/velocity -> thrust vector; attitude -> PWM -> RPM).
P_FOR = np.array([0.4, 0.4, 1.25])
I_FOR = np.array([0.05, 0.05, 0.05])
D_FOR = np.array([0.2, 0.2, 0.5])
P_TOR = np.array([70000.0, 70000.0, 60000.0])
I_TOR = np.array([0.0, 0.0, 500.0])
D_TOR = np.array([20000.0, 20000.0, 12000.0])
PWM2RPM_SCALE = 0.2685
PWM2RPM_CONST = 4070.3
MIN_PWM = 20000.0
MAX_PWM = 65535.0
# PWM mixer for the X frame: pwm_k = thrust_pwm + MIXER[k] . (roll, pitch, yaw) torque commands.
MIXER = np.array([[-0.5, -0.5, -1.0], [-0.5, 0.5, 1.0], [0.5, 0.5, -1.0], [0.5, -0.5, 1.0]])  # [4, 3]
POS_INTEGRAL_CLIP_XY = 2.0
POS_INTEGRAL_CLIP_Z = 0.15
ATT_INTEGRAL_CLIP_XY = 1.0
ATT_INTEGRAL_CLIP_Z = 1500.0
TORQUE_CMD_CLIP = 3200.0
