"""Checks specific to the ``object`` suite (LIBERO-Object-shaped: pick the named grocery)."""

import math

import numpy as np
import pytest
from envs_helpers import run_expert_episode

from tclewm_rl.envs import list_tasks, make_env, make_expert
from tclewm_rl.envs.core import TableTopSim
from tclewm_rl.envs.init_states import load_init_states
from tclewm_rl.envs.objects import Basket
from tclewm_rl.envs.registry import get_task
from tclewm_rl.envs.tasks import object as object_suite

TASKS = list_tasks("object")


def test_ten_tasks_one_per_grocery_with_distinct_instructions():
    assert len(TASKS) == 10
    specs = [get_task("object", t) for t in TASKS]
    assert sorted(s.target for s in specs) == sorted(object_suite.GROCERIES)
    assert len({s.language for s in specs}) == 10
    for s in specs:
        assert s.target.replace("_", " ") in s.language
        names = [o.name for o in s.objects]
        assert len(names) == 6 and names.count(object_suite.BASKET) == 1
        assert isinstance(s.object_map[object_suite.BASKET], Basket)
        assert s.success.container == object_suite.BASKET and s.success.obj == s.target


def test_every_grocery_is_a_distractor_equally_often():
    counts = {n: 0 for n in object_suite.GROCERIES}
    for target, others in object_suite.DISTRACTORS.items():
        assert target not in others and len(set(others)) == 4
        for o in others:
            counts[o] += 1
    assert set(counts.values()) == {4}


@pytest.mark.parametrize("task", TASKS[:3])
def test_layout_separated_reachable_and_both_basket_sides(task):
    spec = get_task("object", task)
    objs = spec.object_map
    rng = np.random.default_rng(0)
    sides = set()
    for _ in range(100):
        poses = spec.layout.sample(rng, objs)
        assert set(poses) == set(objs)
        sides.add(poses[object_suite.BASKET].y > 0)
        names = list(poses)
        for i, a in enumerate(names):
            assert math.hypot(poses[a].x, poses[a].y) <= 0.67 + 1e-9
            for b in names[i + 1 :]:
                d = math.hypot(poses[a].x - poses[b].x, poses[a].y - poses[b].y)
                assert d >= objs[a].footprint_radius + objs[b].footprint_radius + 0.045
    assert sides == {True, False}, "the basket must appear on both sides of the workspace"


def test_scatter_layout_reports_impossible_regions():
    from tclewm_rl.envs.objects import Block
    from tclewm_rl.envs.tasks.base import Place

    tight = Place(x=(0.40, 0.41), y=(0.0, 0.01))
    layout = object_suite.ScatterLayout({"a": tight, "b": tight}, restarts=2, tries_per_object=5)
    with pytest.raises(RuntimeError, match="could not place"):
        layout.sample(np.random.default_rng(0), {"a": Block("a"), "b": Block("b")})


def test_eval_init_states_match_scene_and_start_unsolved():
    for task in TASKS:
        spec = get_task("object", task)
        states = load_init_states("object", task)
        assert len(states) == 50
        sim = TableTopSim(spec, cameras=())
        for state in states[:2]:
            sim.reset(state=state)
            assert not sim.success(), f"{task}: the target must not start in the basket"


def test_expert_from_eval_state_succeeds():
    env = make_env("object", TASKS[-1], cameras=())
    ok, grasped, steps = run_expert_episode(env, make_expert(env, seed=0), init_state_index=7)
    assert ok and grasped and steps < env.max_steps
    env.close()
