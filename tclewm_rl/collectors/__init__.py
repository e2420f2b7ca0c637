"""tclewm_rl.collectors: TorchRL collectors for expert demonstrations (and closed-loop evaluation)."""

# torchrl.envs, imported below, imports MuJoCo, which fixes its GL backend then (tclewm_rl.gl).
from tclewm_rl.gl import default_headless_gl

default_headless_gl()

from tclewm_rl.collectors.demos import (  # noqa: E402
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
