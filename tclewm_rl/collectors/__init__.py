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
    torchrl_collectors,
)
from tclewm_rl.collectors.evaluate import (  # noqa: E402
    EvalConfig,
    EvalInitStates,
    evaluate,
    make_bc_actor,
    make_eval_env,
    summarize_rollouts,
)

__all__ = [
    "CollectConfig",
    "EvalConfig",
    "EvalInitStates",
    "collect_demonstrations",
    "episode_succeeded",
    "evaluate",
    "make_bc_actor",
    "make_collector",
    "make_eval_env",
    "split_rollout",
    "summarize_rollouts",
    "torchrl_collectors",
]
