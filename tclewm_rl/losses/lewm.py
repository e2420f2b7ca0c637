"""The LeWM world-model objective: next-latent prediction + lambda * SIGReg (Raw or TC)."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives.common import LossModule

from tclewm_rl import keys
from tclewm_rl.losses.distributed import all_reduce_sum, is_distributed
from tclewm_rl.losses.prediction import prediction_mse
from tclewm_rl.losses.sigreg import Centering, SIGRegConfig, SIGRegLoss, sigreg_statistic, window_mean

__all__ = ["LeWMLossConfig", "LeWMLoss"]


@dataclass
class LeWMLossConfig:
    """Configuration of :class:`LeWMLoss` (defaults: the paper's TC-LeWM).

    Attributes:
        method: ``"raw"`` (Raw LeWM, SIGReg on z) or ``"tc"`` (TC-LeWM, SIGReg on the temporally
            centred residual r = z - z_bar).
        sigreg_weight: lambda (paper: 0.09).
        window: W frames per centering window (paper: 4 = the training clip). Used by the TC
            target and, for both methods, by the persistent/residual diagnostics. >= 2.
        centering: ``"block"`` (non-overlapping windows, the paper) or ``"sliding"``.
        num_directions: J SIGReg directions per step (paper: 1024).
        knots: EP quadrature knots on [0, t_max] (17).
        t_max: EP integration range (3.0).
        seed: base seed of the direction stream (``None``: drawn from torch's global RNG).
        diagnostics: also report variance allocation, latent std and EP of z and r (no gradient;
            costs one extra forward-only SIGReg evaluation).
    """

    method: Literal["raw", "tc"] = "tc"
    sigreg_weight: float = 0.09
    window: int = 4
    centering: Centering = "block"
    num_directions: int = 1024
    knots: int = 17
    t_max: float = 3.0
    seed: int | None = None
    diagnostics: bool = True

    def __post_init__(self):
        if self.method not in ("raw", "tc"):
            raise ValueError(f"method={self.method!r} must be 'raw' (Raw LeWM) or 'tc' (TC-LeWM)")
        if not self.sigreg_weight >= 0:
            raise ValueError(f"sigreg_weight={self.sigreg_weight} must be >= 0 (paper: 0.09)")
        if self.window < 2:
            raise ValueError(
                f"window={self.window} must be >= 2: with W = 1 the residual z_t - mean(z_t) is "
                "identically 0, so TC-LeWM has no target and the variance split is meaningless. "
                "Use W = the training clip length (paper: 4)."
            )
        # The remaining fields are validated by SIGRegConfig when the loss is built.

    def sigreg_config(self) -> SIGRegConfig:
        """The :class:`SIGRegConfig` of this loss's SIGReg term (the method picks its target)."""
        return SIGRegConfig(
            target="residual" if self.method == "tc" else "latent",
            window=self.window,
            centering=self.centering,
            num_directions=self.num_directions,
            knots=self.knots,
            t_max=self.t_max,
            seed=self.seed,
            weight=self.sigreg_weight,
        )


class LeWMLoss(LossModule):
    """LeWM world-model loss ``L = MSE(z_hat_{t+1}, z_{t+1}) + lambda * SIGReg(target)``.

    ``method="raw"``: SIGReg on the latents z (LeWorldModel, arXiv:2603.19312). ``method="tc"``:
    SIGReg on the temporally centred residual ``r_t = z_t - z_bar_t`` (TC-LeWM), z_bar the mean over
    the window of W frames. Both terms are as in :class:`~tclewm_rl.losses.PredictionLoss` and
    :class:`~tclewm_rl.losses.SIGRegLoss` (no stop-gradient, no EMA target; SIGReg exact under
    ``torch.distributed``).

    Two ways to use it:

    - with a ``world_model`` (a TensorDict module, e.g. ``TensorDictSequential(encoder,
      predictor)``, that reads the batch and writes ``latent`` and ``pred_latent``): the loss runs it
      on a shallow copy of the batch (the caller's tensordict is not modified; for a ``[*B, T]``
      batch the copy's batch size is ``[*B]``, so ``pred_latent`` may have T-1 steps) and its
      parameters are the loss's parameters, so ``optim(loss.parameters())`` trains the world model -- the
      pattern of TorchRL's ``DreamerModelLoss``;
    - without one: the input must already hold ``latent [*B, T, D]`` and ``pred_latent``
      (``[*B, T, D]`` or ``[*B, T-1, D]``, step t predicting z_{t+1}); tensors can be passed as
      keywords, ``loss(latent=z, pred_latent=z_hat)``.

    Args:
        world_model (TensorDictModuleBase, optional): writes ``latent`` and ``pred_latent``.

    Keyword Args:
        method, sigreg_weight, window, centering, num_directions, knots, t_max, seed,
        diagnostics: see :class:`LeWMLossConfig`.
        group: process group of the distributed SIGReg (default: the world).

    Outputs (empty batch size): ``loss_pred``, ``loss_sigreg`` (= lambda x statistic; their sum is
    the objective) and, detached, ``sigreg`` (the unweighted statistic) and, with
    ``diagnostics=True``: ``var_persistent`` and ``var_residual`` (per-dimension variance of z_bar
    and r over all samples and frames, averaged over dimensions -- the paper's variance
    allocation), ``latent_std`` (per-dimension std of z, averaged), ``ep_latent`` and
    ``ep_residual`` (SIGReg statistic of z and of r with this step's directions). Under
    ``torch.distributed`` all of them are global (reduced over ranks).

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule, TensorDictSequential
        >>> encoder = TensorDictModule(nn.Linear(10, 16), in_keys=["observation"], out_keys=["latent"])
        >>> predictor = TensorDictModule(nn.Linear(16, 16), in_keys=["latent"], out_keys=["pred_latent"])
        >>> loss = LeWMLoss(TensorDictSequential(encoder, predictor), method="tc", num_directions=64, seed=0)
        >>> batch = TensorDict({"observation": torch.randn(32, 4, 10)}, batch_size=[32, 4])  # [B, T]
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_pred', 'loss_sigreg']
        >>> (out["loss_pred"] + out["loss_sigreg"]).backward()
        >>> "latent" in batch.keys()  # the caller's batch is left as it was
        False
        >>> z, z_hat = torch.randn(32, 4, 16), torch.randn(32, 4, 16)
        >>> out = LeWMLoss(method="raw", num_directions=64)(TensorDict(latent=z, pred_latent=z_hat))
        >>> float(out["sigreg"]) == float(out["ep_latent"])  # Raw LeWM regularises z itself
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            latent (NestedKey): encoder latents ``[*B, T, D]``. Defaults to ``"latent"``.
            pred_latent (NestedKey): predictor outputs, step t predicting z_{t+1}. Defaults to
                ``"pred_latent"``.
        """

        latent: NestedKey = keys.LATENT
        pred_latent: NestedKey = keys.PRED_LATENT

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    _diagnostic_keys = ["var_persistent", "var_residual", "latent_std", "ep_latent", "ep_residual"]

    world_model: TensorDictModuleBase | None

    def __init__(
        self,
        world_model: TensorDictModuleBase | None = None,
        *,
        method: Literal["raw", "tc"] = "tc",
        sigreg_weight: float = 0.09,
        window: int = 4,
        centering: Centering = "block",
        num_directions: int = 1024,
        knots: int = 17,
        t_max: float = 3.0,
        seed: int | None = None,
        diagnostics: bool = True,
        group=None,
    ) -> None:
        config = LeWMLossConfig(
            method=method,
            sigreg_weight=sigreg_weight,
            window=window,
            centering=centering,
            num_directions=num_directions,
            knots=knots,
            t_max=t_max,
            seed=seed,
            diagnostics=diagnostics,
        )
        super().__init__()
        self.config = config
        self.out_keys = ["loss_pred", "loss_sigreg", "sigreg"] + (
            self._diagnostic_keys if diagnostics else []
        )
        self.world_model = world_model
        # Holds the direction stream (its counter is saved in this loss's state_dict).
        self.sigreg_loss = SIGRegLoss.from_config(config.sigreg_config(), group=group)
        self.group = group

    @classmethod
    def from_config(cls, cfg: LeWMLossConfig, world_model: TensorDictModuleBase | None = None, *, group=None):
        """Build the loss from a :class:`LeWMLossConfig`."""
        return cls(world_model, **cfg.__dict__, group=group)

    def set_step(self, step: int) -> None:
        """Tie the SIGReg direction stream to an external step (see :class:`SIGRegLoss`)."""
        self.sigreg_loss.set_step(step)

    @contextlib.contextmanager
    def diagnostics_off(self):
        """Within this context the loss skips its diagnostics (their extra SIGReg evaluation), e.g.
        on the training steps that are not logged; the losses themselves are unchanged."""
        saved = self.config.diagnostics
        self.config.diagnostics = False
        try:
            yield self
        finally:
            self.config.diagnostics = saved

    # -- keys ------------------------------------------------------------------------------
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        if self.world_model is not None:
            wm = self.world_model
            wm = wm if hasattr(wm, "in_keys") else wm.module  # e.g. DistributedDataParallel(world_model)
            return list(wm.in_keys)
        return [self.tensor_keys.latent, self.tensor_keys.pred_latent]

    @in_keys.setter
    def in_keys(self, values):
        pass

    # -- maths -----------------------------------------------------------------------------
    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Run the world model (if any) and compute the losses and diagnostics."""
        if self.world_model is not None:
            tensordict = tensordict.copy()
            if tensordict.batch_dims >= 2:
                # [*B, T] windows: the world model runs on a [*B] view, so that a predictor that
                # predicts only the T-1 frames with a target can write pred_latent [*B, T-1, D].
                tensordict.batch_size = tensordict.batch_size[:-1]
            tensordict = self.world_model(tensordict)
        z = tensordict.get(self.tensor_keys.latent)
        z_hat = tensordict.get(self.tensor_keys.pred_latent)
        cfg = self.config
        if cfg.method == "raw" and cfg.diagnostics and z.dim() >= 3 and cfg.window > z.shape[-2]:
            raise ValueError(
                f"window={cfg.window} is longer than the T = {z.shape[-2]} frames of the clip. With "
                "method='raw' the window only sets the persistent/residual diagnostics: pass "
                "window <= T or diagnostics=False."
            )
        loss_pred = prediction_mse(z_hat, z)
        x = self.sigreg_loss.target_samples(z)  # [T, N, D]
        directions = self.sigreg_loss.draw_directions(x.shape[-1], z.device)
        stat = sigreg_statistic(x, directions, knots=cfg.knots, t_max=cfg.t_max, group=self.group)
        out = {"loss_pred": loss_pred, "loss_sigreg": cfg.sigreg_weight * stat, "sigreg": stat.detach()}
        if cfg.diagnostics:
            out.update(self._diagnostics(z.detach(), directions, stat.detach()))
        return TensorDict(out, batch_size=[])

    @torch.no_grad()
    def _diagnostics(self, z: Tensor, directions: Tensor, stat: Tensor) -> dict[str, Tensor]:
        cfg = self.config
        *_, t, d = z.shape
        zf = z.reshape(-1, t, d).float()  # [N, T, D]
        zbar = window_mean(zf, cfg.window, centering=cfg.centering)
        r = zf - zbar
        if cfg.method == "tc":
            ep_residual = stat
            ep_latent = sigreg_statistic(
                zf.transpose(0, 1), directions, knots=cfg.knots, t_max=cfg.t_max, group=self.group
            )
        else:
            ep_latent = stat
            ep_residual = sigreg_statistic(
                r.transpose(0, 1), directions, knots=cfg.knots, t_max=cfg.t_max, group=self.group
            )
        # Per-dimension moments in float64, summed over ranks so the variances are global.
        parts = [x.reshape(-1, d).double() for x in (zbar, r, zf)]
        moments = torch.stack([torch.stack([p.sum(0), p.square().sum(0)]) for p in parts])  # [3, 2, D]
        count = torch.tensor([float(parts[0].shape[0])], dtype=torch.float64, device=z.device)
        if is_distributed(self.group):
            flat = all_reduce_sum(torch.cat([moments.reshape(-1), count]), self.group)
            moments, count = flat[:-1].view_as(moments), flat[-1:]
        mean = moments[:, 0] / count
        var = (moments[:, 1] / count - mean.square()).clamp_min(0)  # [3, D], population variance
        return {
            "var_persistent": var[0].mean().float(),
            "var_residual": var[1].mean().float(),
            "latent_std": var[2].sqrt().mean().float(),
            "ep_latent": ep_latent.float(),
            "ep_residual": ep_residual.float(),
        }
