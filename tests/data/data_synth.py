"""Synthetic episodes in exactly docs/design.md's key layout, for data tests that do not need the env."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from tclewm_rl import keys as K

N_JOINTS = 6


def make_episode(
    n: int, task: int = 0, *, image_size: int = 16, seed: int = 0, privileged: bool = True
) -> TensorDict:
    """One complete episode [n]: both views, proprio, action, task_id, ("next", flags)."""
    g = torch.Generator().manual_seed(seed)
    last = torch.arange(n).eq(n - 1).unsqueeze(-1)
    td = TensorDict(
        {
            K.PIXELS_AGENTVIEW: torch.randint(
                0, 256, (n, 3, image_size, image_size), dtype=torch.uint8, generator=g
            ),
            K.PIXELS_WRIST: torch.randint(
                0, 256, (n, 3, image_size, image_size), dtype=torch.uint8, generator=g
            ),
            K.ACTION: torch.rand(n, K.ACTION_DIM, generator=g) * 2 - 1,
            K.EE_POS: torch.rand(n, 3, generator=g),
            K.EE_QUAT: torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
            K.GRIPPER_QPOS: torch.rand(n, 2, generator=g) * 0.04,
            K.JOINT_POS: torch.randn(n, N_JOINTS, generator=g),
            K.JOINT_VEL: torch.randn(n, N_JOINTS, generator=g),
            K.TASK_ID: torch.full((n,), task, dtype=torch.long),
            (K.NEXT, K.DONE): last,
            (K.NEXT, K.TERMINATED): last.clone(),
            (K.NEXT, K.TRUNCATED): torch.zeros(n, 1, dtype=torch.bool),
            (K.NEXT, K.SUCCESS): last.clone(),
            (K.NEXT, K.REWARD): last.float(),
            # what a collector adds and the dataset must drop
            ("collector", "traj_ids"): torch.zeros(n, dtype=torch.long),
            (K.NEXT, K.PIXELS, K.AGENTVIEW): torch.zeros(n, 3, image_size, image_size, dtype=torch.uint8),
        },
        batch_size=[n],
    )
    if privileged:
        td.set((K.PRIVILEGED, "object_pose"), torch.randn(n, 7, generator=g))
    return td


def make_episodes(count: int, *, n_tasks: int = 2, min_len: int = 20, image_size: int = 16, seed: int = 0):
    return [
        make_episode(min_len + (3 * i) % 11, task=i % n_tasks, image_size=image_size, seed=seed + i)
        for i in range(count)
    ]
