"""Every registered robot controller on sensed states; the nominal one is the flocking law."""

import numpy as np
import pytest

from physics_server.flocking import A_MAX, flocking_acceleration
from physics_server.observation import ACTIVE_CHANNEL
from swarm_runtime import codec
from swarm_runtime.config import RunConfig
from swarm_runtime.controllers import CONTROLLERS
from swarm_runtime.wire_spec import WireSpec

WIRE = WireSpec.default()


def _state(rng: np.random.Generator, active: bool, k: int, m: int) -> codec.State:
    obs = rng.uniform(-1, 1, WIRE.obs_width).astype(np.float32)
    obs[ACTIVE_CHANNEL] = 1.0 if active else 0.0
    return codec.State(sender=0, episode=0, step=3, obs=obs, neighbors=tuple(range(1, k + 1)),
                       rel_pos=rng.normal(0, 0.1, (k, 2)).astype(np.float32),
                       rel_vel=rng.normal(0, 0.5, (k, 2)).astype(np.float32),
                       avoid_rel_pos=rng.normal(0, 0.04, (m, 2)).astype(np.float32), listen=(), final=False)


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_every_controller_commands_a_bounded_finite_acceleration(name):
    controller = CONTROLLERS[name]()
    rng = np.random.default_rng(0)
    for k, m in ((0, 0), (1, 0), (6, 3), (20, 9)):
        acc = controller.command(_state(rng, True, k, m))
        assert acc.shape == (2,) and acc.dtype == np.float32 and np.isfinite(acc).all()
        assert np.linalg.norm(acc) <= A_MAX * (1 + 1e-5)
        assert not np.any(controller.command(_state(rng, False, k, m)))  # inactive: no command
    RunConfig(robots=4, controller=name)  # every registered name is accepted by the config


def test_nominal_controller_is_the_flocking_law_on_local_offsets():
    st = _state(np.random.default_rng(1), True, 5, 2)
    expected = flocking_acceleration(st.rel_pos, st.rel_vel, np.ones(5, dtype=bool), st.obs[2:4], st.obs[4:6],
                                     avoid_rel_pos=st.avoid_rel_pos, avoid_mask=np.ones(2, dtype=bool))
    np.testing.assert_array_equal(CONTROLLERS["nominal"]().command(st), np.asarray(expected, dtype=np.float32))
    with pytest.raises(ValueError, match="unknown controller"):
        RunConfig(robots=4, controller="nope")
