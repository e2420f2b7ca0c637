"""Meta-World's scripted policy for a task as a batched ``TensorDictModule`` writing ``"action"``.

Meta-World ships one hand-written policy per v3 task (``metaworld.policies.ENV_POLICY_MAP``), a pure
function of the raw 39-D goal-observable observation. The env carries that observation as
``("privileged", "state")``, so the expert reads only that key and works on the env itself, on a
``TransformedEnv`` around it, and on ``ParallelEnv``/``SerialEnv``/collectors of the same task.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from tclewm_rl import keys
from tclewm_rl.envs.metaworld.env import ACTION_DIM, STATE, STATE_DIM


class ScriptedPolicy(nn.Module):
    """Meta-World's scripted policy of ``task`` over a batch of states ``[*B, 39] -> [*B, 4]``.

    Examples:
        >>> policy = ScriptedPolicy("reach-v3")
        >>> policy(torch.zeros(2, 5, 39)).shape
        torch.Size([2, 5, 4])
    """

    def __init__(self, task: str):
        super().__init__()
        from metaworld.policies import ENV_POLICY_MAP

        if task not in ENV_POLICY_MAP:
            valid = sorted(ENV_POLICY_MAP)
            raise KeyError(f"Meta-World has no scripted policy for {task!r}; tasks with one: {valid}")
        self.task = task
        self.policy = ENV_POLICY_MAP[task]()

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        *batch, dim = state.shape
        if dim != STATE_DIM:
            raise ValueError(f"state must end in {STATE_DIM} values (Meta-World's observation), got {dim}")
        flat = state.detach().reshape(-1, dim).cpu().double().numpy()
        with warnings.catch_warnings():
            # move() warns whenever a gain saturates; the env clips the action to [-1, 1] anyway
            warnings.simplefilter("ignore", UserWarning)
            actions = [self.policy.get_action(s) for s in flat]
        actions = np.stack(actions) if actions else np.zeros((0, ACTION_DIM))
        actions = np.clip(actions, -1.0, 1.0).astype(np.float32)
        return torch.from_numpy(actions).reshape(*batch, ACTION_DIM).to(state.device)


def make_scripted_expert(task: str) -> TensorDictModule:
    """:class:`ScriptedPolicy` of ``task`` reading ``("privileged", "state")`` and writing ``"action"``.

    Examples:
        >>> from tensordict import TensorDict
        >>> expert = make_scripted_expert("reach-v3")
        >>> expert(TensorDict({"privileged": {"state": torch.zeros(39)}}))["action"].shape
        torch.Size([4])
    """
    return TensorDictModule(ScriptedPolicy(task), in_keys=[STATE], out_keys=[keys.ACTION])
