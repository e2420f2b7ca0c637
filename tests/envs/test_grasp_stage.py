"""The ``grasped`` stage (paper: a target object lifted >= 3 cm above its settled height) on real envs."""

import mujoco
import pytest

from tclewm_rl import keys
from tclewm_rl.envs import list_suites, list_tasks, make_env
from tclewm_rl.envs.objects import COLORS, Block, Button
from tclewm_rl.envs.predicates import Pressed
from tclewm_rl.envs.registry import get_task
from tclewm_rl.envs.tasks.base import Place, RegionLayout, TaskSpec


def _lift(env, name: str, dz: float) -> bool:
    """Raise ``name`` by ``dz`` in the physics state; the env's ``grasped`` observation after it."""
    sim = env.sim
    adr = sim._free_qadr[name]
    sim.data.qpos[adr + 2] += dz
    sim.data.qvel[:] = 0
    mujoco.mj_forward(sim.model, sim.data)
    return bool(env._obs_td(sim.observe())[keys.GRASPED])


@pytest.mark.parametrize("dz, want", [(0.05, True), (0.02, False)])
def test_long_task_counts_the_second_stage_target(dz, want):
    # red_block is the first-stage target; lifting only the second-stage blue_block is a grasp too
    env = make_env("long", "put_red_block_in_bowl_and_blue_block_on_plate", cameras=(), seed=0)
    td = env.reset(init_state_index=0)
    assert not bool(td[keys.GRASPED])
    assert _lift(env, "blue_block", dz) is want
    env.close()


def test_long_task_pushed_object_is_not_a_grasp_target():
    env = make_env("long", "push_can_onto_mat_and_put_bowl_on_plate", cameras=(), seed=0)
    env.reset(init_state_index=0)
    assert env.task.grasp_targets == ("bowl",)
    assert not _lift(env, "yellow_can", 0.05)
    assert _lift(env, "bowl", 0.05)
    env.close()


def test_tasks_without_a_lift_stage_declare_it():
    no_lift = {
        ("goal", "press_button"), ("goal", "push_yellow_can_onto_green_mat"), ("goal", "open_drawer"),
        ("goal", "close_drawer"),
    }  # fmt: skip
    for suite in list_suites():
        for task in list_tasks(suite):
            spec = get_task(suite, task)
            assert spec.has_lift_stage is ((suite, task) not in no_lift), spec.full_name
            assert all(not spec.object_map[o].fixed for o in spec.grasp_targets), spec.full_name
    # every long task lifts something; two of them lift two different objects
    assert sum(len(get_task("long", t).grasp_targets) == 2 for t in list_tasks("long")) == 5


def test_a_fixture_as_grasp_target_is_refused():
    base = dict(suite="demo", name="press", language="press the button", objects=(Button("button"),
                Block("red_block", rgba=COLORS["red"])),
                layout=RegionLayout({"button": Place(x=(0.4, 0.45), y=(0.0, 0.05)),
                                     "red_block": Place(x=(0.55, 0.6), y=(0.0, 0.05))}),
                success=Pressed("button_press"), target="button", max_steps=10, expert=None)  # fmt: skip
    with pytest.raises(ValueError, match="fixture and is never lifted.*grasp_targets=\\(\\)"):
        TaskSpec(**base)
    assert TaskSpec(**base, grasp_targets=()).has_lift_stage is False
    assert TaskSpec(**base, grasp_targets=("red_block",)).grasp_targets == ("red_block",)
    with pytest.raises(ValueError, match="grasp target 'mug'"):
        TaskSpec(**base, grasp_targets=("mug",))
