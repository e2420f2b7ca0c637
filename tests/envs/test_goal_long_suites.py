"""The ``goal`` and ``long`` suites: scene invariants, stage predicates and the non-grasping skills."""

import numpy as np
import pytest
import torch
from envs_helpers import run_expert_episode

from tclewm_rl.envs import make_env, make_expert, registry
from tclewm_rl.envs.objects import Block, Drawer
from tclewm_rl.envs.predicates import And
from tclewm_rl.envs.tasks import goal, long
from tclewm_rl.envs.tasks.base import Place, RegionLayout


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
    assert {t.name: dict(t.joint_init) for t in goal.TASKS if t.joint_init} == {
        "close_drawer": {"drawer_slide": (0.7, 1.0)}
    }, "only close_drawer may start from another drawer state"


def test_goal_suite_has_the_issue_goal_kinds():
    """place, stack, push, open/close, press (issue #2's list for the goal suite)."""
    names = registry.list_tasks("goal")
    for kind in ("put_", "stack_", "push_", "open_drawer", "close_drawer", "press_"):
        assert any(n.startswith(kind) for n in names), (kind, names)


def test_drawer_tasks_start_unsolved():
    """open_drawer starts closed, close_drawer 70-100 % open, on fresh seeds and the eval states."""
    for task, lo, hi in (("open_drawer", 0.0, 0.01), ("close_drawer", 0.69, 1.0)):
        env = make_env("goal", task, cameras=(), seed=0)
        travel = env.task.object_map["drawer"].travel
        for kw in ({}, {"init_state_index": 0}, {"init_state_index": 49}):
            td = env.reset(**kw)
            frac = float(td["privileged", "drawer_slide"][0]) / travel
            assert lo <= frac <= hi, (task, kw, frac)
            assert not bool(td["success"]), (task, kw)


def test_layout_keeps_the_drawer_travel_clear():
    """Every object's footprint stays clear of the cabinet and its fully opened drawer."""
    objects = goal.TASKS[0].object_map
    rng = np.random.default_rng(0)
    box = goal.swept_box(objects["drawer"])
    for _ in range(200):
        poses = goal.SCENE_LAYOUT.sample(rng, objects)
        for name, p in poses.items():
            if name != "drawer":
                need = objects[name].footprint_radius + goal.SCENE_LAYOUT.gap
                assert goal.clearance_to_box(poses["drawer"], box, (p.x, p.y)) >= need, name


def test_fixture_layout_rejects_bad_input():
    movable = RegionLayout({"b": Place(x=(0.4, 0.5), y=(0.0, 0.1))})
    with pytest.raises(ValueError, match="both as fixtures"):
        goal.FixtureLayout({"b": Place(x=(0.6, 0.6), y=(0.2, 0.2))}, movable)
    with pytest.raises(ValueError, match="gap=-0.1"):
        goal.FixtureLayout({}, movable, gap=-0.1)
    # a block region entirely inside the drawer's travel can never be placed
    trapped = goal.FixtureLayout(
        {"d": Place(x=(0.5, 0.5), y=(0.0, 0.0))},
        RegionLayout({"b": Place(x=(0.40, 0.41), y=(0.0, 0.01))}),
        max_tries=20,
    )
    with pytest.raises(RuntimeError, match="clear of the fixtures"):
        trapped.sample(np.random.default_rng(0), {"d": Drawer("d"), "b": Block("b")})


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


@pytest.mark.parametrize(
    "task",
    ["push_yellow_can_onto_green_mat", "press_button", "put_bowl_on_plate", "open_drawer", "close_drawer"],
)
def test_goal_skill_experts_succeed(task):
    """The non-placing skills (push, press, rim grasp, drawer) on two fresh seeds."""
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


def test_opening_the_drawer_disturbs_nothing_else():
    """The drawer's travel is free: a full open moves only the drawer (and never lifts it)."""
    env = make_env("goal", "open_drawer", cameras=(), seed=4)
    td = env.rollout(env.max_steps, make_expert(env, seed=4))
    nxt = td["next"]
    travel = env.task.object_map["drawer"].travel
    assert bool(nxt["success"][-1]) and float(nxt["privileged", "drawer_slide"][-1, 0]) > 0.6 * travel
    assert not bool(nxt["grasped"].any())
    for o in env.task.objects:
        if not o.fixed:
            moved = torch.linalg.norm(
                nxt["privileged", f"{o.name}_pose"][-1, :3] - td["privileged", f"{o.name}_pose"][0, :3]
            )
            assert float(moved) < 0.005, f"{o.name} moved {float(moved):.3f} m while opening the drawer"
