import numpy as np
import pytest
import torch
from envs_helpers import all_tasks
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from tclewm_rl import keys
from tclewm_rl.envs import make_env


@pytest.mark.parametrize("suite,task", all_tasks())
def test_check_env_specs_every_task(suite, task):
    env = make_env(suite, task, seed=0)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td[keys.PIXELS_AGENTVIEW].dtype == torch.uint8
    assert td[keys.PIXELS_WRIST].shape == (3, 64, 64)
    assert td[keys.JOINT_POS].shape == (6,)
    assert td[keys.TASK_ID].dtype == torch.int64 and td[keys.TASK_ID].shape == ()
    for key in (keys.SUCCESS, keys.GRASPED):
        assert td[key].dtype == torch.bool and td[key].shape == (1,)
    env.close()


@pytest.mark.parametrize("size", [64, 128])
def test_image_sizes(size):
    env = make_env("smoke", "pick_place_bowl", image_size=size, seed=0)
    td = env.rollout(2)
    assert td["next", "pixels", "agentview"].shape == (2, 3, size, size)
    assert td["next", "pixels", "wrist"].shape == (2, 3, size, size)
    # images are not blank: the scene has structure in both views
    for cam in keys.CAMERAS:
        assert td["next", keys.PIXELS, cam].float().std() > 10


def test_same_seed_identical_frames_different_seed_differs():
    def frames(seed):
        env = make_env("smoke", "pick_place_bowl", seed=seed)
        torch.manual_seed(0)  # random actions from the spec
        td = env.rollout(5)
        return td["next", "pixels", "agentview"], td["next", "pixels", "wrist"], td["next", "privileged"]

    a, b = frames(3), frames(3)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert (a[2] == b[2]).all()
    c = frames(4)
    assert not torch.equal(a[0], c[0])


def test_reset_to_init_state_is_exact_and_layouts_vary():
    env = make_env("smoke", "pick_place_bowl", seed=0, cameras=())
    p0 = env.reset(init_state_index=7)["privileged", "red_block_pose"]
    env.reset()  # something else in between
    p1 = env.reset(TensorDict({"init_state_index": torch.tensor(7)}, []))["privileged", "red_block_pose"]
    assert torch.equal(p0, p1)
    p2 = env.reset(init_state_index=8)["privileged", "red_block_pose"]
    assert not torch.allclose(p0, p2)
    with pytest.raises(IndexError, match="out of range"):
        env.reset(init_state_index=50)


def test_eval_init_states_cycle():
    env = make_env("smoke", "pick_place_bowl", cameras=(), eval_init_states=True)
    ref = make_env("smoke", "pick_place_bowl", cameras=())
    for i in range(3):
        got = env.reset()["privileged", "red_block_pose"]
        assert torch.equal(got, ref.reset(init_state_index=i)["privileged", "red_block_pose"])


@pytest.mark.parametrize(
    "bad,match",
    [
        (torch.zeros(6), "shape"),
        (torch.zeros(2, 7), "shape"),
        (torch.tensor([0, 0, float("nan"), 0, 0, 0, 0]), "finite"),
        (torch.tensor([0, 0, 0, float("inf"), 0, 0, 0]), "finite"),
    ],
)
def test_bad_actions_raise(bad, match):
    env = make_env("smoke", "pick_place_bowl", cameras=(), seed=0)
    td = env.reset()
    with pytest.raises(ValueError, match=match):
        env.step(td.set("action", bad))


def test_bad_image_size_and_camera():
    with pytest.raises(ValueError, match="image_size=65 is not supported"):
        make_env("smoke", "pick_place_bowl", image_size=65)
    with pytest.raises(ValueError, match="cameras=\\('frontview',\\)"):
        make_env("smoke", "pick_place_bowl", cameras=("frontview",))


def test_truncation_and_step_counter():
    env = make_env("smoke", "pick_place_bowl", cameras=(), seed=0, max_steps=4)
    td = env.rollout(10, break_when_any_done=True)
    assert td.shape == (4,)
    assert td["next", "truncated"][-1].item() and not td["next", "terminated"].any()
    assert td["step"].tolist() == [0, 1, 2, 3]


def test_joint_pos_bounded_and_wrapped_around_home():
    from tclewm_rl.envs import robot

    env = make_env("smoke", "pick_place_bowl", cameras=(), seed=0)
    q = env.reset()[keys.JOINT_POS].numpy()
    np.testing.assert_allclose(q, robot.HOME_QPOS, atol=0.03)
