"""cf2x URDF, rotor forces, drag and the vectorised DSL PID (physics_server.crazyflie)."""

import xml.etree.ElementTree as ET

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from physics_server.crazyflie import params as cf
from physics_server.crazyflie.control import PerDroneDSLPID, VectorDSLPID, matrix_to_rpy, quat_to_matrix
from physics_server.crazyflie.world import CrazyflieWorld, drag_force, rotor_wrench


@pytest.fixture
def world():
    w = CrazyflieWorld(1, 240)
    yield w
    w.close()


def test_urdf_loads_with_published_mass_and_inertia(world):
    world.reset(np.array([[0.0, 0.0, 1.0]]))
    info = world.dynamics_info(0)
    assert info[0] == pytest.approx(cf.MASS)
    assert np.allclose(info[2], [cf.IXX, cf.IYY, cf.IZZ], rtol=1e-9)
    props = ET.parse(cf.URDF_PATH).getroot().find("properties").attrib
    assert float(props["arm"]) == cf.ARM and float(props["kf"]) == cf.KF and float(props["km"]) == cf.KM
    assert float(props["thrust2weight"]) == cf.THRUST2WEIGHT
    assert np.allclose([float(props["drag_coeff_xy"]), float(props["drag_coeff_z"])], cf.DRAG_COEFF[1:])
    cyl = ET.parse(cf.URDF_PATH).getroot().find("link/collision/geometry/cylinder").attrib
    assert float(cyl["radius"]) == cf.COLLISION_RADIUS and float(cyl["length"]) == cf.COLLISION_HEIGHT


def test_two_worlds_in_one_process_stay_separate():
    # Every PyBullet call names its client: reads and forces go to their own world (a thrust applied
    # in one world must not move the other one).
    a, b = CrazyflieWorld(2, 240), CrazyflieWorld(2, 240)
    try:
        a.reset(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]]))
        b.reset(np.array([[5.0, 5.0, 2.0], [6.0, 5.0, 2.0]]))
        for _ in range(24):
            a.step(np.full((2, 4), 25000.0))  # well above hover: climbs
            b.step(np.zeros((2, 4)))  # rotors off: falls
        assert np.all(a.states.pos[:, 2] > 1.0) and np.all(b.states.pos[:, 2] < 2.0)
        assert np.allclose(a.states.pos[:, :2], [[0.0, 0.0], [1.0, 0.0]], atol=1e-6)
        assert np.allclose(b.states.pos[:, :2], [[5.0, 5.0], [6.0, 5.0]], atol=1e-6)
    finally:
        a.close()
        b.close()


def test_rotor_wrench_hover_and_moments():
    thrust, torque = rotor_wrench(np.full((1, 4), cf.HOVER_RPM))
    assert thrust[0] == pytest.approx(cf.MASS * cf.GRAVITY)
    assert np.allclose(torque, 0.0, atol=1e-12)
    # Speeding up the +y rotors (2, 3) rolls positively; the +x rotors (0, 3) pitch negatively.
    rpm = np.full((1, 4), cf.HOVER_RPM)
    rpm[0, [2, 3]] += 100.0
    assert rotor_wrench(rpm)[1][0, 0] > 0
    rpm = np.full((1, 4), cf.HOVER_RPM)
    rpm[0, [0, 3]] += 100.0
    assert rotor_wrench(rpm)[1][0, 1] < 0


def test_drag_opposes_velocity_and_scales_with_rotor_speed():
    rng = np.random.default_rng(0)
    rotation = Rotation.random(64, random_state=1).as_matrix()  # [64, 3, 3]
    vel = rng.normal(size=(64, 3))
    rpm = rng.uniform(8000, 20000, size=(64, 4))
    drag = drag_force(rotation, vel, rpm)
    assert np.all(np.einsum("ni,ni->n", drag, vel) < 0)  # opposes the velocity
    assert np.allclose(drag_force(rotation, vel, 2 * rpm), 2 * drag)  # linear in rotor speed
    assert np.allclose(drag_force(rotation, 3 * vel, rpm), 3 * drag)  # linear in velocity
    assert np.allclose(drag_force(rotation, vel, np.zeros_like(rpm)), 0.0)
    # Level drone: horizontal drag = -kxy * sum(omega) * v.
    level = np.broadcast_to(np.eye(3), (1, 3, 3))
    d = drag_force(level, np.array([[1.0, 0.0, 0.0]]), np.full((1, 4), 60.0 / (2 * np.pi)))
    assert np.allclose(d, [[-4 * cf.DRAG_COEFF[0], 0.0, 0.0]])


def test_drag_slows_a_drone_in_flight(world):
    # Same controller and set-point for 1 s, with and without drag: drag leaves the drone slower
    # (pure velocity mode has no integral action on the velocity error).
    speeds = []
    for drag in (False, True):
        world.drag = drag
        world.reset(np.array([[0.0, 0.0, 1.0]]))
        pid = VectorDSLPID(1, 1 / 40)
        s = world.states
        target = np.array([[0.0, 0.0, 1.0]])
        for _ in range(40):
            rpm = pid.compute(s.pos, s.quat, s.vel, s.pos * [1, 1, 0] + target, np.array([[0.5, 0, 0]]))
            for _ in range(6):
                s = world.step(rpm)
        speeds.append(np.linalg.norm(s.vel[0, :2]))
    assert speeds[1] < speeds[0]


def test_hover_holds_altitude(world):
    world.reset(np.array([[0.5, 0.5, 1.0]]))
    pid = VectorDSLPID(1, 1 / 40)
    s, alts = world.states, []
    target = s.pos.copy()
    for _ in range(80):  # 2 s at 40 Hz, 6 physics steps each
        rpm = pid.compute(s.pos, s.quat, s.vel, target, np.zeros((1, 3)))
        for _ in range(6):
            s = world.step(rpm)
            alts.append(s.pos[0, 2])
    assert np.max(np.abs(np.array(alts) - 1.0)) < 0.03
    assert np.linalg.norm(s.pos[0, :2] - 0.5) < 0.03


def test_vectorised_pid_equals_per_drone_reference():
    rng = np.random.default_rng(3)
    n = 12
    vec = VectorDSLPID(n, 1 / 40)
    refs = [PerDroneDSLPID(1 / 40) for _ in range(n)]
    for _ in range(5):  # several calls: integrators and the previous attitude carry over
        pos = rng.normal(size=(n, 3))
        quat = Rotation.from_euler("xyz", rng.uniform(-0.4, 0.4, size=(n, 3))).as_quat()
        vel = rng.normal(size=(n, 3))
        target_pos = pos + rng.normal(scale=0.5, size=(n, 3))
        target_vel = rng.normal(scale=0.5, size=(n, 3))
        yaw = rng.uniform(-0.5, 0.5, size=n)
        got = vec.compute(pos, quat, vel, target_pos, target_vel, yaw)
        want = np.stack([refs[i].compute(pos[i], quat[i], vel[i], target_pos[i], target_vel[i], yaw[i])
                         for i in range(n)])
        assert got.shape == (n, 4)
        assert np.allclose(got, want, rtol=1e-9, atol=1e-6)
        assert np.ptp(got) > 0  # random states give different, non-trivial commands
        # The split form the engine uses: outer loop once, inner loop at the physics rate.
        rotation = quat_to_matrix(quat)
        thrust, target_r = vec.position_control(pos, rotation, vel, target_pos, target_vel, yaw)
        got = vec.attitude_control(rotation, thrust, target_r, 1 / 240)
        want = []
        for i in range(n):
            thrust_i, target_r_i = refs[i].position_control(pos[i], quat[i], vel[i], target_pos[i],
                                                            target_vel[i], yaw[i])
            want.append(refs[i].attitude_control(quat[i], thrust_i, target_r_i, 1 / 240))
        assert np.allclose(got, np.stack(want), rtol=1e-9, atol=1e-6)


def test_rotation_helpers_match_scipy():
    rot = Rotation.random(50, random_state=4)
    quat = rot.as_quat()  # [50, 4] x, y, z, w
    assert np.allclose(quat_to_matrix(quat), rot.as_matrix(), atol=1e-12)
    assert np.allclose(quat_to_matrix(3.0 * quat), rot.as_matrix(), atol=1e-12)  # normalises
    small = Rotation.from_euler("xyz", np.random.default_rng(5).uniform(-1.2, 1.2, size=(50, 3)))
    assert np.allclose(matrix_to_rpy(small.as_matrix()), small.as_euler("xyz"), atol=1e-10)


def _max_body_rate(world, attitude_every_physics_step: bool) -> float:
    """Fly 2 s at 0.3 m/s diagonally with the outer loop at 40 Hz; max |body rate| of the last second."""
    world.reset(np.array([[0.0, 0.0, 1.0]]))
    pid = VectorDSLPID(1, 1 / 40)
    s, rates = world.states, []
    target_vel = np.array([[0.24, -0.18, 0.0]])
    for tick in range(80):
        target_pos = np.array([[s.pos[0, 0], s.pos[0, 1], 1.0]])  # velocity mode
        if attitude_every_physics_step:
            thrust, target_r = pid.position_control(s.pos, s.rotation, s.vel, target_pos, target_vel)
        else:
            rpm = pid.compute(s.pos, s.quat, s.vel, target_pos, target_vel)
        for _ in range(6):
            if attitude_every_physics_step:
                rpm = pid.attitude_control(world.states.rotation, thrust, target_r, 1 / 240)
            s = world.step(rpm)
            if tick >= 40:
                rates.append(np.abs(s.ang_vel[0]).max())
    return max(rates)


def test_attitude_loop_at_physics_rate_removes_the_40hz_limit_cycle(world):
    # Why the engine closes the attitude loop at 240 Hz: at 40 Hz the DSL gains limit-cycle.
    assert _max_body_rate(world, attitude_every_physics_step=True) < 0.1
    assert _max_body_rate(world, attitude_every_physics_step=False) > 0.5
