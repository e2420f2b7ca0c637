import gymnasium as gym
import numpy as np

from tclewm_rl.envs import gym_registration


def test_gym_make_reset_step():
    ids = gym_registration.register_envs()
    assert "tclewm/spatial-pick_block_next_to_can-v0" in ids
    env = gym.make("tclewm/smoke-pick_place_bowl-v0", image_size=64)
    obs, info = env.reset(seed=0)
    assert obs["agentview"].shape == (64, 64, 3) and obs["agentview"].dtype == np.uint8
    assert env.observation_space.contains(obs)
    obs2, r, term, trunc, info = env.step(env.action_space.sample())
    assert obs2["wrist"].shape == (64, 64, 3) and not term and not trunc
    env.reset(options={"init_state_index": 3})
    env.close()
