"""World-model losses as TorchRL ``LossModule`` classes.

- :class:`PredictionLoss`: teacher-forced next-latent MSE (LeWM).
- :class:`SIGRegLoss`: SIGReg on the latent (Raw LeWM) or on the temporally centred residual
  (TC-LeWM), exact under ``torch.distributed``.
- :class:`LeWMLoss`: prediction + lambda * SIGReg, with the variance-allocation diagnostics.
- :class:`FlowMatchingBCLoss`: the flow-matching behaviour-cloning loss of the policy head.
- :class:`MLPBCLoss`: CortexBench's MSE behaviour-cloning loss of the MLP head.

Each composes alone in a user's own loop::

    pred_loss, sig_loss = PredictionLoss(), SIGRegLoss("residual", window=4)
    td = world_model(batch)  # writes "latent" [B, T, D] and "pred_latent"
    loss = pred_loss(td)["loss_pred"] + 0.09 * sig_loss(td)["loss_sigreg"]
"""

# torchrl.envs, imported below, imports MuJoCo, which fixes its GL backend then (tclewm_rl.gl).
from tclewm_rl.gl import default_headless_gl

default_headless_gl()

from tclewm_rl.losses.flow_matching import FlowMatchingBCLoss  # noqa: E402
from tclewm_rl.losses.lewm import LeWMLoss, LeWMLossConfig  # noqa: E402
from tclewm_rl.losses.mlp_bc import MLPBCLoss  # noqa: E402
from tclewm_rl.losses.prediction import PredictionLoss, prediction_mse  # noqa: E402
from tclewm_rl.losses.sigreg import (  # noqa: E402
    SIGRegConfig,
    SIGRegLoss,
    ep_knots_and_weights,
    ep_null_mean,
    epps_pulley,
    sample_directions,
    sigreg_statistic,
    temporal_residual,
    window_mean,
)

__all__ = [
    "FlowMatchingBCLoss",
    "LeWMLoss",
    "LeWMLossConfig",
    "MLPBCLoss",
    "PredictionLoss",
    "prediction_mse",
    "SIGRegConfig",
    "SIGRegLoss",
    "ep_knots_and_weights",
    "ep_null_mean",
    "epps_pulley",
    "sample_directions",
    "sigreg_statistic",
    "temporal_residual",
    "window_mean",
]
