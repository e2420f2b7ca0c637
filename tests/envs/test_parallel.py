import functools

import torch
from torchrl.envs import ParallelEnv

from tclewm_rl.collectors.demos import torchrl_collectors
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
    Collector, _ = torchrl_collectors()  # without TorchRL's WeightUpdaterBase deprecation warnings
    collector = Collector(
        functools.partial(make_env, "smoke", "pick_place_bowl", cameras=()),
        expert,
        frames_per_batch=40,
        total_frames=80,
        auto_register_policy_transforms=False,  # as the library's collectors: the env is used as given
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0].numel() == 40
    assert batches[-1]["next", "proprio", "ee_pos"].isfinite().all()


def test_yielding_parallel_env_matches_parallel_env():
    # Same seeds, same actions -> the same observations as TorchRL's ParallelEnv: only the
    # parent's wait loop differs.
    from tclewm_rl.envs import make_parallel_env

    create = functools.partial(make_env, "smoke", "pick_place_bowl", image_size=64)
    actions = torch.rand(2, 4, 7) * 2 - 1
    outs = []
    for penv in (make_parallel_env(2, "smoke", "pick_place_bowl", image_size=64),
                 ParallelEnv(2, create, mp_start_method="spawn")):  # fmt: skip
        try:
            penv.set_seed(3)
            td = penv.reset()
            frames = []
            for t in range(actions.shape[1]):
                td["action"] = actions[:, t]
                td = penv.step(td)
                frames.append(td["next", "pixels", "agentview"].clone())
                td = td["next"].clone()
            outs.append(torch.stack(frames, 1))
        finally:
            penv.close()
    assert outs[0].shape == (2, 4, 3, 64, 64)
    assert torch.equal(outs[0], outs[1])
    assert not torch.equal(outs[0][0], outs[0][1])  # the workers were seeded differently


def test_make_parallel_env_bad_input():
    import pytest

    from tclewm_rl.envs import make_parallel_env

    with pytest.raises(ValueError, match="num_workers"):
        make_parallel_env(0, "smoke", "pick_place_bowl")
    with pytest.raises((KeyError, ValueError), match="no_such_task"):
        make_parallel_env(2, "smoke", "no_such_task")
