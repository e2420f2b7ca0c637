import functools

import torch
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv

from tclewm_rl.envs import make_env, make_expert


def test_parallel_env_and_collector():
    create = functools.partial(make_env, "smoke", "pick_place_bowl", image_size=64)
    # spawn: earlier tests created EGL contexts in this process; forked workers would hang on them
    penv = ParallelEnv(2, create, mp_start_method="spawn")
    try:
        penv.set_seed(0)
        td = penv.rollout(3)
        assert td["next", "pixels", "agentview"].shape == (2, 3, 3, 64, 64)
        # the two workers got different seeds -> different layouts
        p = td[:, 0]["privileged", "red_block_pose"]
        assert not torch.allclose(p[0], p[1])
    finally:
        penv.close()

    expert = make_expert(create(cameras=()), seed=0)
    collector = Collector(
        functools.partial(make_env, "smoke", "pick_place_bowl", cameras=()),
        expert,
        frames_per_batch=40,
        total_frames=80,
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0].numel() == 40
    assert batches[-1]["next", "proprio", "ee_pos"].isfinite().all()
