"""The ``goal`` and ``long`` suites: scene invariants, stage predicates and the non-grasping skills."""

import numpy as np
import pytest
import torch
from envs_helpers import run_expert_episode

from tclewm_rl.envs import make_env, make_expert, registry
from tclewm_rl.envs.predicates import And
from tclewm_rl.envs.tasks import goal, long


def test_both_suites_have_ten_distinct_tasks():
    for suite, module in (("goal", goal), ("long", long)):
        names = registry.list_tasks(suite)
        assert len(names) == 10, f"{suite}: {names}"
        languages = [t.language for t in module.TASKS]
        assert len(set(languages)) == 10, f"{suite}: instructions must tell the tasks apart: {languages}"


def test_goal_suite_is_one_fixed_scene():
    """LIBERO-Goal: the same objects in every task, so only the instruction identifies the goal."""
    scenes = {tuple(o.name for o in t.objects) for t in goal.TASKS}
    assert len(scenes) == 1, scenes
    assert all(t.layout is goal.SCENE_LAYOUT for t in goal.TASKS)


def test_long_tasks_are_two_stage_conjunctions():
    for t in long.TASKS:
        assert isinstance(t.success, And) and len(t.success.terms) == 2, t.name
        assert t.max_steps > max(g.max_steps for g in goal.TASKS), t.name


def test_long_success_needs_both_stages():
    env = make_env("long", "put_red_block_in_bowl_and_blue_block_on_plate", cameras=(), seed=3)
    env.reset()
    sim = env.sim
    first, second = env.task.success.terms
    assert not first(sim.view) and not second(sim.view) and not sim.success()


def test_mat_is_visual_only():
    env = make_env("goal", "push_yellow_can_onto_green_mat", cameras=(), seed=0)
    env.reset()
    m = env.sim.model
    geoms = [g for g in range(m.ngeom) if m.geom(g).name.startswith("goal_mat/")]
    assert geoms and all(m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 for g in geoms)


@pytest.mark.parametrize("task", ["push_yellow_can_onto_green_mat", "press_button", "put_bowl_on_plate"])
def test_goal_skill_experts_succeed(task):
    """The skills written for this suite (push, press, rim grasp) on two fresh seeds."""
    torch.manual_seed(0)
    env = make_env("goal", task, cameras=())
    expert = make_expert(env, seed=7)
    results = [run_expert_episode(env, expert, seed=s) for s in (101, 102)]
    assert all(r[0] for r in results), f"goal/{task}: {results}"
    if task == "put_bowl_on_plate":
        assert all(r[1] for r in results), "the bowl must be lifted (grasped stage)"


def test_push_moves_can_without_lifting_it():
    env = make_env("goal", "push_yellow_can_onto_green_mat", cameras=(), seed=5)
    expert = make_expert(env, seed=5)
    td = env.rollout(env.max_steps, expert)
    z = td["next", "privileged", "yellow_can_pose"][:, 2]
    xy = td["next", "privileged", "yellow_can_pose"][:, :2]
    assert bool(td["next", "success"][-1])
    assert float(z.max()) < 0.01, "a push must keep the can on the table"
    assert float(torch.linalg.norm(xy[-1] - xy[0])) > 0.1
    assert not bool(td["next", "grasped"].any())


def test_button_latches_and_springs_back():
    env = make_env("goal", "press_button", cameras=(), seed=1, terminate_on_success=False, max_steps=100)
    expert = make_expert(env, seed=1)
    td = env.rollout(100, expert)
    q = td["next", "privileged", "button_press"][:, 0].numpy()
    travel = env.task.object_map["button"].travel
    assert q.max() > 0.7 * travel and q[-1] < 0.3 * q.max(), "pressed, then released by the spring"
    assert bool(td["next", "success"][-1]), "Pressed latches after the cap springs back"
    assert np.all(np.isfinite(q))
