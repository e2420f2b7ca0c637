"""LeWMLoss (pred + lambda * SIGReg) and composing the parts in a custom training loop."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from tclewm_rl import keys
from tclewm_rl.losses import (
    LeWMLoss,
    LeWMLossConfig,
    PredictionLoss,
    SIGRegLoss,
    prediction_mse,
    sample_directions,
    sigreg_statistic,
    temporal_residual,
)


def tiny_world_model(obs_dim=6, d=8, seed=0):
    torch.manual_seed(seed)
    encoder = TensorDictModule(nn.Linear(obs_dim, d), in_keys=["observation"], out_keys=[keys.LATENT])
    predictor = TensorDictModule(
        nn.Linear(d + 2, d), in_keys=["zt_action"], out_keys=[keys.PRED_LATENT]
    )  # reads [z_t, a_t], see concat below
    concat = TensorDictModule(
        lambda z, a: torch.cat([z, a], -1), in_keys=[keys.LATENT, keys.ACTION], out_keys=["zt_action"]
    )
    return encoder, predictor, TensorDictSequential(encoder, concat, predictor)


def linear_system_batch(b=64, t=4, obs_dim=6, seed=0, state_dim=6):
    """Clips of a linear system x_{t+1} = A x_t + B a_t seen through a fixed random map.

    The system is fixed (generator seed 0); ``seed`` only draws the initial states and actions.
    """
    g = torch.Generator().manual_seed(0)
    a_mat = 0.9 * torch.linalg.qr(torch.randn(state_dim, state_dim, generator=g))[0]
    b_mat = torch.randn(state_dim, 2, generator=g)
    obs_map = torch.randn(state_dim, obs_dim, generator=g)
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(b, state_dim, generator=g)
    acts = torch.randn(b, t, 2, generator=g)
    states = []
    for k in range(t):
        states.append(s)
        s = s @ a_mat.T + acts[:, k] @ b_mat.T
    obs = torch.stack(states, 1) @ obs_map
    return TensorDict({"observation": obs, keys.ACTION: acts}, batch_size=[b, t])


@pytest.mark.parametrize("method", ["raw", "tc"])
def test_world_model_mode_trains_encoder_and_predictor_and_leaves_the_batch(method):
    encoder, predictor, wm = tiny_world_model()
    loss = LeWMLoss(wm, method=method, num_directions=32, seed=0)
    batch = linear_system_batch()
    before = batch.clone()
    out = loss(batch)
    assert set(batch.keys()) == set(before.keys())
    assert (batch == before).all()
    (out["loss_pred"] + out["loss_sigreg"]).backward()
    for module in (encoder, predictor):
        for p in module.parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0
    # the loss owns the world model's parameters (optim(loss.parameters()) trains it)
    assert {id(p) for p in wm.parameters()} == {id(p) for p in loss.parameters()}
    assert set(loss.in_keys) == {"observation", keys.ACTION}


@pytest.mark.parametrize("method", ["raw", "tc"])
def test_tensor_mode_equals_its_parts(method):
    z = torch.randn(32, 4, 8, dtype=torch.float64)
    z_hat = torch.randn(32, 4, 8, dtype=torch.float64)
    out = LeWMLoss(method=method, sigreg_weight=0.09, num_directions=16, seed=4)(latent=z, pred_latent=z_hat)
    out = dict(zip(LeWMLoss(method=method).out_keys, out))
    a = sample_directions(8, 16, seed=4, step=0, dtype=torch.float64)
    r = temporal_residual(z, 4)
    ep_z, ep_r = sigreg_statistic(z.transpose(0, 1), a), sigreg_statistic(r.transpose(0, 1), a)
    torch.testing.assert_close(out["loss_pred"], prediction_mse(z_hat, z))
    target_ep = ep_r if method == "tc" else ep_z
    torch.testing.assert_close(out["loss_sigreg"], 0.09 * target_ep)
    torch.testing.assert_close(out["sigreg"], target_ep)
    torch.testing.assert_close(out["ep_latent"], ep_z.float())
    torch.testing.assert_close(out["ep_residual"], ep_r.float())
    sig = SIGRegLoss("residual" if method == "tc" else "latent", num_directions=16, seed=4)
    torch.testing.assert_close(out["sigreg"], sig(latent=z)[1])


def test_variance_diagnostics():
    g = torch.Generator().manual_seed(0)
    n, t, d = 4096, 4, 6
    c = 2.0 * torch.randn(n, 1, d, generator=g)  # persistent, var 4
    eps = 0.5 * torch.randn(n, t, d, generator=g)  # within-window, var 0.25 -> residual 0.25 * 3/4
    z = c + eps
    out = LeWMLoss(method="tc", num_directions=16, seed=0)(TensorDict(latent=z, pred_latent=z))
    assert out["var_persistent"].item() == pytest.approx(4.0 + 0.25 / 4, rel=0.05)
    assert out["var_residual"].item() == pytest.approx(0.25 * 3 / 4, rel=0.05)
    var_z = z.reshape(-1, d).var(0, unbiased=False).mean()
    torch.testing.assert_close(out["var_persistent"] + out["var_residual"], var_z, rtol=1e-4, atol=0)
    torch.testing.assert_close(out["latent_std"], z.reshape(-1, d).std(0, unbiased=False).mean())
    # a latent constant over the clip has no residual at all, and TC-LeWM says so loudly
    flat = LeWMLoss(method="tc", num_directions=16, seed=0)(
        TensorDict(latent=c.expand(n, t, d), pred_latent=z)
    )
    assert flat["var_residual"] == 0 and flat["sigreg"] > 100


def test_refusals_and_config():
    with pytest.raises(ValueError, match="window=1 must be >= 2"):
        LeWMLoss(method="tc", window=1)
    with pytest.raises(ValueError, match="method='vicreg'"):
        LeWMLossConfig(method="vicreg")
    with pytest.raises(ValueError, match="longer than the T = 4 frames"):
        LeWMLoss(method="tc", window=8, num_directions=4)(
            latent=torch.randn(8, 4, 3), pred_latent=torch.randn(8, 4, 3)
        )
    with pytest.raises(ValueError, match="diagnostics=False"):
        LeWMLoss(method="raw", window=8, num_directions=4)(
            latent=torch.randn(8, 4, 3), pred_latent=torch.randn(8, 4, 3)
        )
    raw = LeWMLoss(method="raw", window=8, num_directions=4, diagnostics=False)
    out = raw(TensorDict(latent=torch.randn(8, 4, 3), pred_latent=torch.randn(8, 4, 3)))
    assert set(out.keys()) == {"loss_pred", "loss_sigreg", "sigreg"}
    loss = LeWMLoss.from_config(LeWMLossConfig(method="raw", sigreg_weight=0.01, seed=2))
    assert loss.config.sigreg_weight == 0.01 and loss.sigreg_loss.seed == 2


def test_state_dict_carries_the_direction_stream():
    _, _, wm = tiny_world_model()
    loss = LeWMLoss(wm, num_directions=8, seed=7)
    batch = linear_system_batch(b=16)
    loss(batch)
    _, _, wm2 = tiny_world_model(seed=1)
    loss2 = LeWMLoss(wm2, num_directions=8)
    loss2.load_state_dict(loss.state_dict())
    assert (loss2.sigreg_loss.seed, loss2.sigreg_loss.step) == (7, 1)
    a, b = loss(batch), loss2(batch)
    torch.testing.assert_close(a["loss_sigreg"], b["loss_sigreg"])
    torch.testing.assert_close(a["loss_pred"], b["loss_pred"])
    loss.set_step(0)
    first = LeWMLoss(wm, num_directions=8, seed=7)(batch)
    torch.testing.assert_close(loss(batch)["sigreg"], first["sigreg"])


def test_custom_training_loop_composing_prediction_and_sigreg():
    """The README recipe: your own modules, your own loop, the two losses added by hand."""
    torch.manual_seed(0)
    encoder = nn.Linear(6, 6)
    predictor = nn.Linear(6 + 2, 6)
    pred_loss = PredictionLoss()
    sig_loss = SIGRegLoss("residual", window=4, num_directions=64, seed=0)
    optim = torch.optim.Adam([*encoder.parameters(), *predictor.parameters()], lr=1e-2)
    history = []
    for step in range(60):
        batch = linear_system_batch(b=128, seed=step)
        z = encoder(batch["observation"])  # [B, T, D]
        z_hat = predictor(torch.cat([z, batch[keys.ACTION]], -1))  # step t predicts z_{t+1}
        loss = pred_loss(latent=z, pred_latent=z_hat) + 0.09 * sig_loss(latent=z)[0]
        optim.zero_grad()
        loss.backward()
        optim.step()
        history.append(loss.item())
    first, last = sum(history[:5]) / 5, sum(history[-5:]) / 5
    assert last < 0.2 * first, (first, last)


def test_world_model_predictor_ignores_the_last_frame_without_target():
    # Issue 11: with T frames only the T-1 predictions that have a target are computed; the last
    # frame's action feeds no output, so it cannot enter the predictor projector's training-mode
    # BatchNorm statistics (on the old code it did, and changed every other prediction).
    from tclewm_rl.modules import EncoderConfig, PredictorConfig, WorldModelConfig
    from tclewm_rl.trainers.world_model import build_world_model

    cfg = WorldModelConfig(
        EncoderConfig(image_size=16, patch_size=8, width=24, depth=1, heads=2, latent_dim=12, proj_hidden=32),
        PredictorConfig(depth=1, heads=2, dim_head=8, mlp_dim=32, proj_hidden=32, dropout=0.0),
    )
    torch.manual_seed(0)
    wm = build_world_model(cfg, torch.zeros(7), torch.ones(7), targets_only=True).train()
    for block in wm["predictor"].module.predictor.blocks:  # AdaLN-zero: actions act only once trained
        nn.init.normal_(block.modulation[-1].weight, std=0.5)
    loss = LeWMLoss(wm, method="tc", num_directions=16, seed=0, diagnostics=False)
    g = torch.Generator().manual_seed(0)
    b, t = 6, 4
    px = {v: torch.randint(0, 256, (b, t, 3, 16, 16), dtype=torch.uint8, generator=g) for v in keys.CAMERAS}
    act = torch.randn(b, t, 28, generator=g)
    garbage = act.clone()
    garbage[:, -1] = 100 * torch.randn(b, 28, generator=g)
    bn = wm["predictor"].module.predictor.projector.norm
    values, stats = [], []
    for a in (act, garbage):
        bn.reset_running_stats()
        loss.set_step(0)
        out = loss(TensorDict({keys.PIXELS: px, keys.ACTION: a}, batch_size=[b, t]))
        values.append(out["loss_pred"].detach())
        stats.append(bn.running_var.clone())
    torch.testing.assert_close(values[0], values[1], rtol=0, atol=0)
    torch.testing.assert_close(stats[0], stats[1], rtol=0, atol=0)
    # and the predictor computes T-1 outputs
    td = wm(TensorDict({keys.PIXELS: px, keys.ACTION: act}, batch_size=[b]))
    assert td[keys.PRED_LATENT].shape == (b, t - 1, 12)
