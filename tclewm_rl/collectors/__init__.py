"""tclewm_rl.collectors: TorchRL collectors for expert demonstrations (and closed-loop evaluation)."""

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
