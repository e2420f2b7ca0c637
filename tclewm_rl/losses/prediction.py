"""Teacher-forced next-latent prediction loss of LeWM / TC-LeWM."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives.common import LossModule

from tclewm_rl import keys

__all__ = ["prediction_mse", "PredictionLoss"]


def prediction_mse(pred_latent: Tensor, latent: Tensor) -> Tensor:
    """``MSE(z_hat_{t+1}, z_{t+1})`` over every next-frame pair of the clip, in float32.

    Time-step convention (the key vocabulary's: ``pred_latent`` at step t predicts z_{t+1}):
    the predictor outputs at steps ``0 .. T-2`` are compared with the targets ``latent`` at steps
    ``1 .. T-1``. For the paper's T = 4 clips that is h = 3 context positions (the causal predictor
    at step t has seen frames 0..t and actions 0..t). ``pred_latent`` may carry T steps (a predictor
    run over the whole clip, as a TensorDict of batch ``[B, T]`` requires; its last output
    predicts the frame after the clip and has no target, so it is dropped) or T-1 steps (a
    predictor run on the h = T-1 context frames only, as in the LeWM code).

    No stop-gradient: the gradient reaches the predictor through ``pred_latent`` and the encoder
    through both ``pred_latent`` and the target ``latent``.

    Args:
        pred_latent: ``[*B, T or T-1, D]``.
        latent: ``[*B, T, D]``, T >= 2.

    Returns:
        Scalar mean over samples, the T-1 steps and D.

    Examples:
        >>> import torch
        >>> z = torch.arange(4.0).reshape(1, 4, 1)  # z_t = t
        >>> prediction_mse(z + 1, z)  # predicting z_{t+1} = t + 1 exactly
        tensor(0.)
        >>> prediction_mse(z[:, :3], z)  # "no change" prediction: error 1 per step
        tensor(1.)
    """
    if latent.dim() < 2 or latent.shape[-2] < 2:
        raise ValueError(
            f"latent must be [*B, T, D] with T >= 2 frames to have a next-frame target; "
            f"got {tuple(latent.shape)}"
        )
    t = latent.shape[-2]
    if pred_latent.dim() != latent.dim() or pred_latent.shape[-2] not in (t, t - 1):
        raise ValueError(
            f"pred_latent must be [*B, T, D] or [*B, T-1, D] for latent {tuple(latent.shape)} "
            f"(T = {t}); got {tuple(pred_latent.shape)}. pred_latent[..., t, :] must predict "
            "latent[..., t+1, :]."
        )
    pred = pred_latent[..., : t - 1, :]  # steps 0 .. T-2
    target = latent[..., 1:, :]  # steps 1 .. T-1
    if pred.shape != target.shape:
        raise ValueError(
            f"pred_latent {tuple(pred_latent.shape)} and latent {tuple(latent.shape)} disagree "
            "outside the time axis; they must share the batch dims and D"
        )
    return (pred.float() - target.float()).pow(2).mean()


class PredictionLoss(LossModule):
    """Teacher-forced next-latent prediction loss ``MSE(z_hat_{t+1}, z_{t+1})`` (LeWM, arXiv:2603.19312).

    See :func:`prediction_mse` for exactly which time steps are compared: predictor outputs for
    steps 0..T-2 against targets 1..T-1 (h = 3 context positions for T = 4). No stop-gradient and
    no EMA target, as in LeWM.

    Keyword Args:
        weight (float): multiplies the MSE in ``loss_pred``. Default 1.0.

    Outputs: ``loss_pred`` (scalar).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> loss = PredictionLoss()
        >>> z = torch.randn(8, 4, 16)  # [B, T, D]
        >>> z_hat = torch.randn(8, 4, 16, requires_grad=True)  # step t predicts z_{t+1}
        >>> out = loss(TensorDict({"latent": z, "pred_latent": z_hat}, batch_size=[8, 4]))
        >>> out["loss_pred"].backward()
        >>> bool(z_hat.grad[:, -1].abs().sum() == 0)  # the last step has no target
        True
        >>> bool(loss(latent=z, pred_latent=z_hat) == out["loss_pred"])
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            latent (NestedKey): the encoder latents z ``[*B, T, D]`` (targets). Defaults to ``"latent"``.
            pred_latent (NestedKey): the predictor outputs ``[*B, T or T-1, D]``, step t predicting
                z_{t+1}. Defaults to ``"pred_latent"``.
        """

        latent: NestedKey = keys.LATENT
        pred_latent: NestedKey = keys.PRED_LATENT

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_pred"]

    def __init__(self, *, weight: float = 1.0) -> None:
        if not weight >= 0:
            raise ValueError(f"{weight=} must be >= 0")
        super().__init__()
        self.weight = float(weight)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        return [self.tensor_keys.latent, self.tensor_keys.pred_latent]

    @in_keys.setter
    def in_keys(self, values):
        pass

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Compute ``loss_pred`` from ``tensordict``."""
        mse = prediction_mse(
            tensordict.get(self.tensor_keys.pred_latent), tensordict.get(self.tensor_keys.latent)
        )
        return TensorDict({"loss_pred": self.weight * mse}, batch_size=[])
