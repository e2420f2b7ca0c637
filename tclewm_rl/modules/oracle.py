"""The oracle-state baseline of BC: ground-truth proprio + privileged state as the policy's tokens
(the upper bound of what a frozen encoder could give the head)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from tclewm_rl import keys
from tclewm_rl.modules.dit_policy import DiTHead, DiTHeadConfig

__all__ = ["OracleStateHead", "StateFeatures"]


class StateFeatures(TensorDictModuleBase):
    """Concatenates state entries (proprio + privileged) into one "token" ``VISUAL_TOKENS`` [*, 1, F]
    for the oracle-state policy (normalisation and tokenisation happen in :class:`OracleStateHead`).

    Examples:
        >>> from tensordict import TensorDict
        >>> f = StateFeatures([keys.EE_POS, keys.GRIPPER_QPOS])
        >>> td = TensorDict({keys.EE_POS: torch.zeros(4, 3), keys.GRIPPER_QPOS: torch.ones(4, 2)}, [4])
        >>> f(td)[keys.VISUAL_TOKENS].shape
        torch.Size([4, 1, 5])
    """

    def __init__(self, state_keys: Sequence):
        super().__init__()
        self.state_keys = [tuple(k) if isinstance(k, list) else k for k in state_keys]
        self.in_keys = list(self.state_keys)
        self.out_keys = [keys.VISUAL_TOKENS]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.state_keys if k not in tensordict.keys(True, True)]
        if missing:
            raise KeyError(
                f"the oracle-state policy needs {missing}, which the input lacks; it was trained on a "
                "dataset with these proprio/privileged entries: evaluate it on the same suite's envs"
            )
        batch = tensordict.batch_size
        parts = [tensordict.get(k).to(torch.float32).reshape(*batch, -1) for k in self.state_keys]
        tensordict.set(keys.VISUAL_TOKENS, torch.cat(parts, -1).unsqueeze(-2))
        return tensordict


class OracleStateHead(nn.Module):
    """The DiT head on ground-truth state: z-scores the state vector [*, 1, F] with the dataset
    statistics (buffers), maps each state entry (a slice of F) by its own linear layer to one token
    of width C, and runs :class:`DiTHead` over those K tokens. Trains end to end with the head
    (the projection is part of the head, so ``FlowMatchingBCLoss`` updates it).

    Args:
        cfg: the DiT head config (``num_visual_tokens`` = number of state entries K, ``token_dim`` = C).
        dims: size of each state entry (sum = F).
        mean, std: [F] state statistics.

    Examples:
        >>> cfg = DiTHeadConfig(token_dim=8, num_tasks=2, num_visual_tokens=2, width=16, depth=1, heads=2)
        >>> head = OracleStateHead(cfg, [3, 2], torch.zeros(5), torch.ones(5))
        >>> x, g, task = torch.randn(4, 8, 7), torch.rand(4), torch.zeros(4, dtype=torch.long)
        >>> head(x, g, torch.randn(4, 1, 5), task).shape  # state [*, 1, F=5] -> 2 tokens
        torch.Size([4, 8, 7])
    """

    def __init__(self, cfg: DiTHeadConfig, dims: Sequence[int], mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        dims = [int(d) for d in dims]
        if len(dims) != cfg.num_visual_tokens:
            raise ValueError(f"{len(dims)} state entries but cfg.num_visual_tokens={cfg.num_visual_tokens}")
        self.cfg = cfg
        self.dims = dims
        self.dit = DiTHead(cfg)
        self.proj = nn.ModuleList(nn.Linear(d, cfg.token_dim) for d in dims)
        std = torch.as_tensor(std, dtype=torch.float32)
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.where(std < 1e-6, torch.ones_like(std), std))

    def tokenize(self, state: torch.Tensor) -> torch.Tensor:
        """[*, 1, F] → [*, K, C]."""
        if state.shape[-2:] != (1, sum(self.dims)):
            raise ValueError(f"oracle state must be [*, 1, {sum(self.dims)}], got {tuple(state.shape)}")
        x = ((state.squeeze(-2) - self.mean) / self.std).split(self.dims, dim=-1)
        return torch.stack([p(xi) for p, xi in zip(self.proj, x)], dim=-2)

    def prepare(self, tokens: torch.Tensor, task_id: torch.Tensor, *, gammas=None) -> dict:
        return self.dit.prepare(self.tokenize(tokens), task_id, gammas=gammas)

    def velocity(self, noisy_actions: torch.Tensor, gamma: torch.Tensor, ctx: dict) -> torch.Tensor:
        return self.dit.velocity(noisy_actions, gamma, ctx)

    def forward(self, noisy_actions, gamma, tokens, task_id) -> torch.Tensor:
        return self.dit(noisy_actions, gamma, self.tokenize(tokens), task_id)
