"""tclewm_rl.collectors: TorchRL collectors for expert demonstrations (and closed-loop evaluation)."""

import os

# torchrl imports MuJoCo at import time (its custom mujoco envs); MuJoCo picks its GL backend then,
# so the headless default has to be in place before torchrl is imported (as in tclewm_rl.envs).
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


from tclewm_rl.collectors.demos import (
    CollectConfig,
    collect_demonstrations,
    episode_succeeded,
    make_collector,
    split_rollout,
)

__all__ = ["CollectConfig", "collect_demonstrations", "episode_succeeded", "make_collector", "split_rollout"]
