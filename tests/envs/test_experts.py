import pytest
import torch
from envs_helpers import all_tasks, run_expert_episode, sample_tasks
from torchrl.envs import SerialEnv

from tclewm_rl.envs import make_env, make_expert
from tclewm_rl.envs.predicates import In, On


@pytest.mark.parametrize("suite,task", sample_tasks(3))
def test_expert_succeeds_on_sampled_seeds(suite, task):
    env = make_env(suite, task, cameras=())
    expert = make_expert(env, seed=123)
    results = [run_expert_episode(env, expert, seed=s) for s in (11, 12)]
    assert all(r[0] for r in results), f"{suite}/{task}: expert failed on some seeds: {results}"
    if isinstance(env.task.success, On | In):  # placement tasks: success implies the grasp stage
        assert all(r[1] for r in results), "a successful pick-and-place must pass the grasp stage"


def test_expert_is_diverse_across_episodes():
    env = make_env("smoke", "pick_place_bowl", cameras=(), seed=0)
    expert = make_expert(env, seed=0)
    acts = []
    for _ in range(2):
        env.set_seed(5)  # same initial state both times
        acts.append(env.rollout(30, expert)["action"])
    assert not torch.allclose(acts[0], acts[1]), (
        "expert randomization (speed/offsets/noise) must vary episodes"
    )


def test_expert_batched_in_serial_env():
    env = SerialEnv(2, lambda: make_env("smoke", "pick_place_bowl", cameras=()))
    env.set_seed(0)
    expert = make_expert(make_env("smoke", "pick_place_bowl", cameras=()), seed=0)
    td = env.rollout(200, expert, break_when_all_done=True, break_when_any_done=False)
    assert td["next", "success"].any(dim=-2).all(), "both batched episodes must succeed"
    env.close()


def test_make_expert_rejects_other_envs():
    from torchrl.envs import GymEnv  # noqa: F401  (only the type matters)

    with pytest.raises(TypeError, match="make_expert needs a TableTopEnv"):
        make_expert(object())


@pytest.mark.slow
def test_expert_success_table_all_tasks():
    """All registered tasks x 50 fresh seeds; prints the table, requires >= 95 % per task."""
    rows = []
    for suite, task in all_tasks():
        env = make_env(suite, task, cameras=())
        expert = make_expert(env, seed=2024)
        res = [run_expert_episode(env, expert, seed=10_000 + s) for s in range(50)]
        rate = sum(r[0] for r in res) / len(res)
        grasp = sum(r[1] for r in res) / len(res)
        steps = sum(r[2] for r in res if r[0]) / max(1, sum(r[0] for r in res))
        rows.append((suite, task, rate, grasp, steps))
        env.close()
    print("\nsuite     task                                       success  grasp  mean_steps")
    for suite, task, rate, grasp, steps in rows:
        print(f"{suite:9s} {task:42s} {rate:7.0%} {grasp:6.0%} {steps:10.1f}")
    bad = [(s, t, r) for s, t, r, _, _ in rows if r < 0.95]
    assert not bad, f"tasks below 95% expert success: {bad}"
