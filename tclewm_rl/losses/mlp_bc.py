"""CortexBench's behaviour-cloning loss: MSE between the MLP head's action and the expert's."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from tclewm_rl import keys

__all__ = ["MLPBCLoss"]


class MLPBCLoss(LossModule):
    """``loss_bc = ‖π(x) − a‖²`` on standardised actions (CortexBench's ``loss_type: MSE``).

    Args:
        policy: a :class:`~tclewm_rl.modules.mlp_policy.MLPBCPolicy` (anything with ``head``,
            ``normalizer`` and ``features(td)``). Only ``policy.head`` trains: the features are built
            from frozen embeddings (detached) and the policy is held as a plain submodule, so the
            frozen encoder's weights never become loss parameters.

    Keyword Args:
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (per element [*, A]).

    Reads the expert action (``keys.ACTION`` [*, A], raw scale) and the policy's input keys; writes
    ``loss_bc`` and the detached diagnostic ``action_mse_raw`` (MSE in the env's action units).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tclewm_rl.modules.mlp_policy import FRAME_EMBEDDINGS, make_mlp_bc_policy
        >>> policy = make_mlp_bc_policy(embed_dim=8, proprio_dims=[], action_mean=torch.zeros(4),
        ...                             action_std=torch.ones(4))
        >>> loss_fn = MLPBCLoss(policy)
        >>> batch = TensorDict({FRAME_EMBEDDINGS: torch.randn(6, 3, 8), keys.ACTION: torch.rand(6, 4)}, [6])
        >>> out = loss_fn(batch)
        >>> sorted(out.keys())
        ['action_mse_raw', 'loss_bc']
        >>> out["loss_bc"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            action (NestedKey): the expert action [*, A] (raw scale). Defaults to ``keys.ACTION``.
        """

        action: NestedKey = keys.ACTION

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_bc", "action_mse_raw"]

    def __init__(self, policy, *, reduction: str = "mean"):
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"{reduction=} must be 'mean', 'sum' or 'none'")
        super().__init__()
        self.policy = policy
        self.reduction = reduction
        self._in_keys = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        if self._in_keys is None:
            ks = [self.tensor_keys.action, *getattr(self.policy, "in_keys", [])]
            self._in_keys = list(dict.fromkeys(ks))
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.tensor_keys.action, None)
        if action is None:
            raise KeyError(
                f"MLPBCLoss needs the expert action at {self.tensor_keys.action!r} [*, A]; "
                "call set_keys(action=...) if it is stored elsewhere"
            )
        x = self.policy.features(tensordict)  # [*, F], standardised, no encoder gradients
        if action.shape[:-1] != x.shape[:-1]:
            raise ValueError(
                f"action batch shape {tuple(action.shape[:-1])} does not match the features' "
                f"{tuple(x.shape[:-1])}"
            )
        norm = self.policy.normalizer
        pred = self.policy.head(x)  # [*, A], standardised
        err = (pred - norm.normalize(action.float())).pow(2)
        if self.reduction == "mean":
            loss = err.mean()
        elif self.reduction == "sum":
            loss = err.sum()
        else:
            loss = err
        raw = (norm.denormalize(pred.detach()) - action.float()).pow(2).mean()
        return TensorDict({"loss_bc": loss, "action_mse_raw": raw}, [])
