"""PredictionLoss: which time steps are compared, layouts, gradients (no stop-gradient)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from tclewm_rl import keys
from tclewm_rl.losses import PredictionLoss, prediction_mse


def test_compares_predictions_of_steps_0_to_T_minus_2_with_targets_1_to_T_minus_1():
    b, t, d = 3, 4, 5
    z = torch.randn(b, t, d, dtype=torch.float64)
    z_hat = torch.randn(b, t, d, dtype=torch.float64)
    expected = sum(((z_hat[:, s] - z[:, s + 1]) ** 2).mean() for s in range(t - 1)) / (t - 1)
    torch.testing.assert_close(prediction_mse(z_hat, z), expected.float())
    # A predictor run on the h = T-1 context frames only gives the same loss.
    torch.testing.assert_close(prediction_mse(z_hat[:, : t - 1], z), expected.float())
    # The perfect next-latent predictor has zero loss; the identity ("no change") does not.
    assert prediction_mse(torch.cat([z[:, 1:], z[:, :1]], 1), z) == 0
    assert prediction_mse(z, z) > 0


def test_gradient_reaches_predictions_and_targets_but_not_the_unmatched_last_step():
    z = torch.randn(4, 4, 6, requires_grad=True)
    z_hat = torch.randn(4, 4, 6, requires_grad=True)
    td = TensorDict({keys.LATENT: z, keys.PRED_LATENT: z_hat}, batch_size=[4, 4])
    PredictionLoss()(td)["loss_pred"].backward()
    assert z_hat.grad[:, :3].abs().sum() > 0 and z_hat.grad[:, 3].abs().sum() == 0
    # no stop-gradient on the target: the encoder also learns from the target side
    assert z.grad[:, 1:].abs().sum() > 0 and z.grad[:, 0].abs().sum() == 0


def test_batch_layouts_and_weight():
    z = torch.randn(2, 3, 4, 8)
    z_hat = torch.randn(2, 3, 4, 8)
    a = PredictionLoss()(latent=z, pred_latent=z_hat)
    b = PredictionLoss()(latent=z.reshape(6, 4, 8), pred_latent=z_hat.reshape(6, 4, 8))
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(PredictionLoss(weight=0.5)(latent=z, pred_latent=z_hat), 0.5 * a)


def test_bad_shapes_are_refused_with_the_convention():
    with pytest.raises(ValueError, match="T >= 2"):
        prediction_mse(torch.randn(3, 1, 4), torch.randn(3, 1, 4))
    with pytest.raises(ValueError, match=r"must predict\s+latent\[..., t\+1, :\]"):
        prediction_mse(torch.randn(3, 2, 4), torch.randn(3, 4, 4))
    with pytest.raises(ValueError, match="share the batch dims and D"):
        prediction_mse(torch.randn(3, 4, 5), torch.randn(3, 4, 4))


def test_inputs_not_mutated_and_keys_configurable():
    z, z_hat = torch.randn(5, 4, 3), torch.randn(5, 4, 3)
    td = TensorDict({"z": z.clone(), "zh": z_hat.clone()}, batch_size=[5, 4])
    loss = PredictionLoss()
    loss.set_keys(latent="z", pred_latent="zh")
    out = loss(td)
    assert set(td.keys()) == {"z", "zh"} and torch.equal(td["z"], z) and torch.equal(td["zh"], z_hat)
    torch.testing.assert_close(out["loss_pred"], prediction_mse(z_hat, z))
