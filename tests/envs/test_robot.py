import mujoco
import numpy as np
import pytest

from tclewm_rl.envs import make_env, robot
from tclewm_rl.envs.controller import ControllerConfig
from tclewm_rl.envs.core import TableTopSim
from tclewm_rl.envs.experts import R_DOWN
from tclewm_rl.envs.registry import get_task


@pytest.fixture(scope="module")
def sim():
    s = TableTopSim(get_task("smoke", "pick_place_bowl"), cameras=(), arm_noise=0.0)
    s.reset(np.random.default_rng(0))
    return s


def test_home_pose_is_ready_pose(sim):
    tcp = sim.data.site_xpos[sim.tcp_id]
    np.testing.assert_allclose(tcp, [0.5, 0.0, 0.25], atol=0.01)
    np.testing.assert_allclose(sim.data.site_xmat[sim.tcp_id].reshape(3, 3), R_DOWN, atol=0.02)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_slow_translation_tracks_commands(sim, axis):
    """10 steps at 20 % of the max step (3 mm/step) move the tool ~3 cm along the axis, straight."""
    sim.reset(np.random.default_rng(0))
    p0 = sim.data.site_xpos[sim.tcp_id].copy()
    a = np.zeros(7)
    a[axis] = 0.2
    for _ in range(10):
        sim.step(a)
    for _ in range(3):  # let it settle
        sim.step(np.zeros(7))
    d = sim.data.site_xpos[sim.tcp_id] - p0
    assert 0.025 < d[axis] < 0.033, d
    assert np.abs(np.delete(d, axis)).max() < 0.003, d


def test_fast_translation_is_velocity_limited_but_straight(sim):
    """At full command the real Jaco joint velocity limits (36/48 deg/s) bound the speed; the uniform
    joint-step scaling keeps the path straight anyway."""
    sim.reset(np.random.default_rng(0))
    p0 = sim.data.site_xpos[sim.tcp_id].copy()
    a = np.zeros(7)
    a[0] = 1.0
    for _ in range(10):
        sim.step(a)
    d = sim.data.site_xpos[sim.tcp_id] - p0
    assert 0.02 < d[0] <= 0.15, d
    assert np.abs(d[1:]).max() < 0.1 * d[0], d


def test_rotation_command(sim):
    sim.reset(np.random.default_rng(0))
    r0 = sim.data.site_xmat[sim.tcp_id].reshape(3, 3).copy()
    a = np.zeros(7)
    a[5] = 0.1  # yaw about world z, slow enough for the wrist velocity limit
    for _ in range(6):
        sim.step(a)
    for _ in range(5):
        sim.step(np.zeros(7))
    r1 = sim.data.site_xmat[sim.tcp_id].reshape(3, 3)
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, (r1 @ r0.T).flatten())
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    np.testing.assert_allclose(v, [0, 0, 6 * 0.1 * ControllerConfig().max_drot], atol=0.008)


def test_gripper_opens_and_closes(sim):
    sim.reset(np.random.default_rng(0))
    a = np.zeros(7)
    a[6] = 1.0
    for _ in range(8):
        obs = sim.step(a)
    assert obs["gripper_qpos"].max() < 0.003
    a[6] = -1.0
    for _ in range(8):
        obs = sim.step(a)
    np.testing.assert_allclose(obs["gripper_qpos"], robot.FINGER_RANGE[1], atol=0.002)


def _random_walk(n_steps: int, seed: int):
    env = make_env("smoke", "pick_place_bowl", cameras=(), seed=seed, max_steps=10**9)
    sim = env.sim
    sim.reset(np.random.default_rng(seed))
    rng = np.random.default_rng(seed)
    lo = sim.model.jnt_range[sim.controller.joint_ids, 0]
    hi = sim.model.jnt_range[sim.controller.joint_ids, 1]
    limited = sim.model.jnt_limited[sim.controller.joint_ids].astype(bool)
    for i in range(n_steps):
        if i % 200 == 0:
            sim.reset(rng)
        obs = sim.step(rng.uniform(-1, 1, 7))
        q = sim.data.qpos[sim.arm_qadr]
        assert np.all(np.isfinite(sim.data.qpos)) and np.all(np.isfinite(obs["joint_vel"]))
        assert np.all(q[limited] >= lo[limited] - 1e-3) and np.all(q[limited] <= hi[limited] + 1e-3), (i, q)


def test_random_actions_stable_short():
    _random_walk(400, seed=0)


@pytest.mark.slow
def test_random_actions_stable_10k():
    _random_walk(10_000, seed=1)
