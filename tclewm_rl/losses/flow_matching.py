"""Flow-matching behaviour-cloning loss (the paper's L_BC, appendix "Behavior-cloning head")."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from tclewm_rl import keys

__all__ = ["FlowMatchingBCLoss"]


class FlowMatchingBCLoss(LossModule):
    """Conditional flow matching on normalised action chunks (Lipman et al., arXiv:2210.02747).

    With A the normalised expert chunk [*, H, 7], ξ ~ N(0, I), γ ~ U(0, 1) per sample:
    ``X_γ = (1 − γ) ξ + γ A`` and ``loss_bc = ‖v_φ(X_γ, γ, V, i) − (A − ξ)‖²`` (mean over the chunk's
    elements and the batch: MSE).

    Args:
        policy: a :class:`~tclewm_rl.modules.policy.FlowMatchingPolicy` (or anything with
            ``head``, ``normalizer``, ``visual_tokens(td)`` and ``task_ids(td, batch)``). The loss
            uses its frozen encoder / cached tokens for V and its normaliser for A, and trains
            ``policy.head`` only: the policy is held as a plain submodule rather than functionalised
            because there is no target network, and that way the frozen encoder's weights never
            become loss parameters with gradients.

    Keyword Args:
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (per element [*, H, A]).

    Reads ``action_chunk`` (raw, un-normalised expert actions [*, H, 7]), the policy's token and
    task keys, and the optional ``pad_mask`` ([*, H] bool, True = padded step past an episode end,
    excluded from the loss). Writes ``loss_bc`` and detached diagnostics: ``velocity_mse_low_gamma``
    / ``velocity_mse_high_gamma`` (MSE for γ < 0.5 / γ ≥ 0.5), ``pred_velocity_rms``,
    ``target_velocity_rms``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tclewm_rl import keys
        >>> from tclewm_rl.modules.dit_policy import DiTHeadConfig
        >>> from tclewm_rl.modules.policy import VISUAL_TOKENS, make_bc_policy
        >>> cfg = DiTHeadConfig(token_dim=16, num_tasks=3, width=32, depth=1, heads=2)
        >>> policy = make_bc_policy(cfg, action_mean=torch.zeros(7), action_std=torch.ones(7))
        >>> loss_fn = FlowMatchingBCLoss(policy)
        >>> batch = TensorDict({
        ...     VISUAL_TOKENS: torch.randn(4, 34, 16),
        ...     keys.TASK_ID: torch.tensor([0, 1, 2, 0]),
        ...     keys.ACTION_CHUNK: torch.rand(4, 8, 7) * 2 - 1,
        ... }, [4])
        >>> out = loss_fn(batch)
        >>> out["loss_bc"].shape, sorted(out.keys())[:2]
        (torch.Size([]), ['loss_bc', 'pred_velocity_rms'])
        >>> out["loss_bc"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            action_chunk (NestedKey): expert action chunk [*, H, A] (raw scale). Defaults to
                ``keys.ACTION_CHUNK``.
            pad_mask (NestedKey, optional): [*, H] bool, True where the chunk step is padding.
                Defaults to ``None`` (no masking; used only if set and present).
        """

        action_chunk: NestedKey = keys.ACTION_CHUNK
        pad_mask: NestedKey | None = None

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = [
        "loss_bc",
        "pred_velocity_rms",
        "target_velocity_rms",
        "velocity_mse_high_gamma",
        "velocity_mse_low_gamma",
    ]

    def __init__(self, policy, *, reduction: str = "mean"):
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"{reduction=} must be 'mean', 'sum' or 'none'")
        super().__init__()
        self.policy = policy
        self.reduction = reduction
        # The loss follows the policy's own defaults; ACTION_CHUNK is both target and output key.
        self._in_keys = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        if self._in_keys is None:
            ks = [self.tensor_keys.action_chunk, *getattr(self.policy, "in_keys", [])]
            if self.tensor_keys.pad_mask is not None:
                ks.append(self.tensor_keys.pad_mask)
            self._in_keys = list(dict.fromkeys(ks))
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get(self.tensor_keys.action_chunk, None)
        if actions is None:
            raise KeyError(
                f"FlowMatchingBCLoss needs the expert chunk at {self.tensor_keys.action_chunk!r} [*, H, A]; "
                "sample windows with an action chunk or call set_keys(action_chunk=...)"
            )
        tokens = self.policy.visual_tokens(tensordict)  # [*, N, C], no encoder gradients
        batch = tokens.shape[:-2]
        if actions.shape[:-2] != batch:
            raise ValueError(
                f"action chunk batch shape {tuple(actions.shape[:-2])} does not match the tokens' "
                f"{tuple(batch)}"
            )
        task = self.policy.task_ids(tensordict, batch)
        A = self.policy.normalizer.normalize(actions.float())  # [*, H, A]
        xi = torch.randn_like(A)
        gamma = torch.rand(batch, device=A.device, dtype=A.dtype)  # [*]
        g = gamma[..., None, None]
        x_gamma = (1 - g) * xi + g * A
        target = A - xi
        v = self.policy.head(x_gamma, gamma, tokens, task)  # [*, H, A]
        err = (v - target).pow(2)  # [*, H, A]

        mask = None
        if self.tensor_keys.pad_mask is not None:
            pad = tensordict.get(self.tensor_keys.pad_mask, None)
            if pad is not None:
                if pad.shape != err.shape[:-1]:
                    raise ValueError(
                        f"pad_mask must be [*, H] = {tuple(err.shape[:-1])}, got {tuple(pad.shape)}"
                    )
                mask = (~pad.bool()).unsqueeze(-1).expand_as(err)
        loss = self._reduce_loss(err, mask=mask) if mask is not None else self._reduce(err)

        with torch.no_grad():
            # Masked means without .any(): no host sync on GPU; an empty half gives 0/0 = NaN.
            per_sample = err.detach().mean(dim=(-2, -1)).reshape(-1)
            low = (gamma.reshape(-1) < 0.5).to(per_sample.dtype)
            diagnostics = {
                "pred_velocity_rms": v.detach().pow(2).mean().sqrt(),
                "target_velocity_rms": target.pow(2).mean().sqrt(),
                "velocity_mse_low_gamma": (per_sample * low).sum() / low.sum(),
                "velocity_mse_high_gamma": (per_sample * (1 - low)).sum() / (1 - low).sum(),
            }
        return TensorDict({"loss_bc": loss, **diagnostics}, [])

    def _reduce(self, err: torch.Tensor) -> torch.Tensor:
        if self.reduction == "mean":
            return err.mean()
        if self.reduction == "sum":
            return err.sum()
        return err
