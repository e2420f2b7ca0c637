import numpy as np
import pytest

from tclewm_rl.envs import make_env
from tclewm_rl.envs.predicates import In, InRegion, Lifted, On


@pytest.fixture(scope="module")
def sim():
    env = make_env("smoke", "pick_place_bowl", cameras=(), seed=0)
    env.reset()
    return env.sim


def _put(sim, name, xyz):
    adr = sim._free_qadr[name]
    sim.data.qpos[adr : adr + 3] = xyz
    sim.data.qpos[adr + 3 : adr + 7] = [1, 0, 0, 0]
    sim.data.qvel[:] = 0


def test_in_bowl_true_when_dropped_inside_false_outside(sim):
    sim.reset(np.random.default_rng(0))
    bowl = sim.view.pos("bowl")
    _put(sim, "red_block", bowl + [0, 0, 0.03])
    for _ in range(10):
        sim.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert In("red_block", "bowl")(sim.view)
    _put(sim, "red_block", bowl + [0.15, 0, 0.0])
    for _ in range(5):
        sim.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert not In("red_block", "bowl")(sim.view)


def test_lifted_and_region(sim):
    sim.reset(np.random.default_rng(1))
    p = sim.view.pos("red_block")
    assert not Lifted("red_block")(sim.view)
    assert InRegion("red_block", tuple(p[:2] - 0.01), tuple(p[:2] + 0.01))(sim.view)
    _put(sim, "red_block", p + [0, 0, 0.2])
    import mujoco

    mujoco.mj_forward(sim.model, sim.data)
    assert Lifted("red_block", 0.1)(sim.view)


def test_composition_describe():
    p = On("a", "b") & ~Lifted("c") | InRegion("a", (0, 0), (1, 1))
    assert "a on b" in p.describe() and "not" in p.describe()
    with pytest.raises(ValueError, match="2 or 3 values"):
        InRegion("a", (0,), (1,))
