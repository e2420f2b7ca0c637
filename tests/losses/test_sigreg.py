"""Epps-Pulley statistic, temporal centering and SIGRegLoss: maths, invariances, refusals, seeding."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from tclewm_rl import keys
from tclewm_rl.losses import (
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


def ep_numpy(x: np.ndarray, knots: int = 17, t_max: float = 3.0) -> float:
    """Independent reference: N * integral over [-t_max, t_max] of |ecf - phi|^2 * phi.

    Complex exponentials in float64, plain trapezoid rule on the symmetric grid (2K-1 points with
    the same spacing as the K knots on [0, t_max]).
    """
    n = x.shape[0]
    tt = np.linspace(-t_max, t_max, 2 * knots - 1)
    ecf = np.exp(1j * np.outer(tt, x)).mean(axis=1)
    phi = np.exp(-(tt**2) / 2)
    f = np.abs(ecf - phi) ** 2 * phi
    h = tt[1] - tt[0]
    return n * h * (f.sum() - 0.5 * (f[0] + f[-1]))


def direct_sigreg(x: torch.Tensor, a: torch.Tensor, knots: int = 17, t_max: float = 3.0) -> torch.Tensor:
    """The LeWM formula written directly with torch ops (x: [T, N, D], a: [D, J])."""
    t, w = ep_knots_and_weights(knots, t_max, dtype=x.dtype)
    x_t = (x @ a).unsqueeze(-1) * t  # [T, N, J, K]
    err = (x_t.cos().mean(-3) - torch.exp(-0.5 * t**2)).square() + x_t.sin().mean(-3).square()
    return ((err @ w) * x.shape[-2]).mean()


# -- Epps-Pulley statistic -----------------------------------------------------------------------


@pytest.mark.parametrize("knots,t_max", [(17, 3.0), (5, 2.0), (2, 3.0)])
def test_epps_pulley_matches_independent_numpy_reference(knots, t_max):
    rng = np.random.default_rng(0)
    samples = [
        rng.standard_normal(200),
        rng.uniform(-2, 2, 50),
        rng.standard_normal(30) * 0.3 + 1.5,
        np.array([0.0, 0.0, 1.0]),
        rng.standard_normal(7) * 20,  # large arguments exercise the power recurrence
    ]
    for x in samples:
        ref = ep_numpy(x, knots, t_max)
        x64 = torch.from_numpy(x).unsqueeze(-1)  # [N, J=1]
        got64 = epps_pulley(x64, knots=knots, t_max=t_max).item()
        got32 = epps_pulley(x64.float(), knots=knots, t_max=t_max).item()
        assert got64 == pytest.approx(ref, rel=1e-10, abs=1e-12)
        assert got32 == pytest.approx(ref, rel=2e-4, abs=1e-5)


def test_epps_pulley_value_and_gradient_match_direct_formula():
    x = torch.randn(3, 64, 5, dtype=torch.float64) * 1.7 + 0.3  # [..., N, J]
    x1 = x.clone().requires_grad_()
    x2 = x.clone().requires_grad_()
    t, w = ep_knots_and_weights(dtype=torch.float64)
    xt = x2.unsqueeze(-1) * t
    err = (xt.cos().mean(-3) - torch.exp(-0.5 * t**2)) ** 2 + xt.sin().mean(-3) ** 2
    ref = x.shape[-2] * (err * w).sum(-1)
    got = epps_pulley(x1)
    assert got.shape == (3, 5)
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-12)
    g = torch.randn(3, 5, dtype=torch.float64)
    (got * g).sum().backward()
    (ref * g).sum().backward()
    torch.testing.assert_close(x1.grad, x2.grad, rtol=1e-9, atol=1e-12)


def test_epps_pulley_gradcheck():
    x = torch.randn(6, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: epps_pulley(v, knots=6), (x,))


def test_ep_low_for_gaussian_high_for_collapsed_and_shifted():
    g = torch.Generator().manual_seed(0)
    gauss = epps_pulley(torch.randn(512, 2048, generator=g)).mean().item()  # 2048 independent EPs
    collapsed = epps_pulley(torch.full((512, 64), 0.7)).mean().item()
    shifted = epps_pulley(torch.randn(512, 64, generator=g) + 1.0).mean().item()
    narrow = epps_pulley(0.2 * torch.randn(512, 64, generator=g)).mean().item()
    assert gauss == pytest.approx(ep_null_mean(), rel=0.1)  # std of this mean is about 0.02
    for bad in (collapsed, shifted, narrow):
        assert bad > 50 * gauss


def test_sigreg_of_standard_normal_is_near_the_null_mean():
    g = torch.Generator().manual_seed(1)
    z = torch.randn(1024, 4, 64, generator=g)
    a = sample_directions(64, 512, seed=0, step=0)
    assert sigreg_statistic(z.transpose(0, 1), a).item() == pytest.approx(ep_null_mean(), abs=0.2)


# -- SIGReg: per time step over the batch, mean over steps and directions -------------------------


@pytest.mark.parametrize("target", ["latent", "residual"])
def test_sigreg_loss_is_per_time_step_ep_over_the_batch(target):
    z = torch.randn(40, 4, 12, dtype=torch.float64)
    loss = SIGRegLoss(target, window=4, num_directions=16, seed=5)
    got = loss(latent=z)[1]
    a = sample_directions(12, 16, seed=5, step=0, dtype=torch.float64)
    x = temporal_residual(z, 4) if target == "residual" else z
    per_step = [epps_pulley(x[:, s] @ a).mean() for s in range(4)]
    torch.testing.assert_close(got, torch.stack(per_step).mean(), rtol=1e-10, atol=0)
    torch.testing.assert_close(got, direct_sigreg(x.transpose(0, 1), a), rtol=1e-10, atol=0)


def test_sigreg_gradient_matches_direct_formula():
    z = torch.randn(32, 4, 8, dtype=torch.float64)
    a = sample_directions(8, 24, seed=1, step=2, dtype=torch.float64)
    z1, z2 = z.clone().requires_grad_(), z.clone().requires_grad_()
    sigreg_statistic(z1.transpose(0, 1), a).backward()
    direct_sigreg(z2.transpose(0, 1), a).backward()
    torch.testing.assert_close(z1.grad, z2.grad, rtol=1e-9, atol=1e-14)


def test_bf16_latents_give_a_float32_statistic():
    z = torch.randn(64, 4, 16).to(torch.bfloat16)
    a = sample_directions(16, 32, seed=0, step=0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = sigreg_statistic(z.transpose(0, 1), a)
    assert got.dtype == torch.float32
    ref = direct_sigreg(z.double().transpose(0, 1), a.double())
    assert got.item() == pytest.approx(ref.item(), rel=1e-4)


# -- temporal centering -------------------------------------------------------------------------


def test_residual_sigreg_is_invariant_to_a_per_window_constant():
    g = torch.Generator().manual_seed(0)
    b, t, d, w = 48, 8, 10, 4
    z = torch.randn(b, t, d, generator=g, dtype=torch.float64)
    c = 5 * torch.randn(b, t // w, 1, d, generator=g, dtype=torch.float64)  # one constant per window
    z_shift = (z.reshape(b, t // w, w, d) + c).reshape(b, t, d)
    values, grads = {}, {}
    for target in ("residual", "latent"):
        for name, x in (("z", z), ("shift", z_shift)):
            x = x.clone().requires_grad_()
            loss = SIGRegLoss(target, window=w, num_directions=32, seed=3)
            out = loss(latent=x)[0]
            out.backward()
            values[target, name], grads[target, name] = out.item(), x.grad
    assert values["residual", "shift"] == pytest.approx(values["residual", "z"], rel=1e-12)
    torch.testing.assert_close(grads["residual", "shift"], grads["residual", "z"], rtol=1e-9, atol=1e-14)
    # The raw target does see the constant: the invariance above is not vacuous.
    assert abs(values["latent", "shift"] - values["latent", "z"]) > 1.0


def test_zero_residual_is_heavily_penalised():
    n = 256
    z = torch.randn(n, 1, 16).expand(n, 4, 16)  # constant within the window: r == 0
    value = SIGRegLoss("residual", window=4, num_directions=64, seed=0)(latent=z)[1].item()
    t, w = ep_knots_and_weights(dtype=torch.float64)
    expected = n * float((w * (1 - torch.exp(-0.5 * t**2)) ** 2).sum())  # EP of N copies of 0
    assert value == pytest.approx(expected, rel=1e-5)
    assert value > 50 * ep_null_mean()
    # i.i.d. frames of variance 4/3 give residuals r_t ~ N(0, 1) (var(r_t) = (1 - 1/W) var(z_t))
    z_ok = (4 / 3) ** 0.5 * torch.randn(n, 4, 16)
    healthy = SIGRegLoss("residual", window=4, num_directions=64, seed=0)(latent=z_ok)[1]
    assert healthy.item() < 3 * ep_null_mean()


def test_window_mean_and_residual_sliding_against_a_loop():
    z = torch.randn(3, 6, 2, dtype=torch.float64)
    for w in (2, 3, 4, 6):
        ref = torch.empty_like(z)
        for s in range(6):
            lo, hi = max(0, s - (w - 1) // 2), min(5, s + w // 2)
            ref[:, s] = z[:, lo : hi + 1].mean(1)
        torch.testing.assert_close(window_mean(z, w, centering="sliding"), ref)
        torch.testing.assert_close(temporal_residual(z, w, centering="sliding"), z - ref)
    # block: every window's residual has zero mean and z = z_bar + r
    r = temporal_residual(z, 3)
    torch.testing.assert_close(r.reshape(3, 2, 3, 2).mean(2), torch.zeros(3, 2, 2, dtype=torch.float64))
    torch.testing.assert_close(window_mean(z, 3) + r, z)


@pytest.mark.parametrize("centering", ["block", "sliding"])
def test_window_one_is_refused_with_the_reason(centering):
    with pytest.raises(ValueError, match="W = 1 the residual"):
        SIGRegLoss("residual", window=1, centering=centering)
    with pytest.raises(ValueError, match="W = 1"):
        temporal_residual(torch.randn(2, 4, 3), 1, centering=centering)


def test_window_longer_than_clip_or_not_dividing_is_refused_at_forward():
    loss = SIGRegLoss("residual", window=8, num_directions=8)
    with pytest.raises(ValueError, match="longer than the T = 4 frames"):
        loss(latent=torch.randn(16, 4, 3))
    with pytest.raises(ValueError, match="must divide the clip length T = 6"):
        SIGRegLoss("residual", window=4, num_directions=8)(latent=torch.randn(16, 6, 3))
    # sliding windows need not divide T
    SIGRegLoss("residual", window=4, centering="sliding", num_directions=8)(latent=torch.randn(16, 6, 3))


def test_config_validation_messages_show_the_value():
    with pytest.raises(ValueError, match="target='z'"):
        SIGRegConfig(target="z")
    with pytest.raises(ValueError, match="num_directions=0"):
        SIGRegConfig(num_directions=0)
    with pytest.raises(ValueError, match="centering='causal'"):
        SIGRegConfig(centering="causal")
    assert SIGRegLoss.from_config(SIGRegConfig(target="residual", seed=1)).config.target == "residual"


# -- module behaviour ---------------------------------------------------------------------------


def test_gradients_flow_and_inputs_are_not_mutated():
    z = torch.randn(32, 4, 8, requires_grad=True)
    td = TensorDict({keys.LATENT: z}, batch_size=[32, 4])
    before = z.detach().clone()
    out = SIGRegLoss("residual", num_directions=32, seed=0)(td)
    assert set(td.keys()) == {keys.LATENT}
    out["loss_sigreg"].backward()
    assert torch.equal(z.detach(), before)
    assert torch.isfinite(z.grad).all() and z.grad.abs().sum() > 0
    assert not out["sigreg"].requires_grad


def test_batch_layouts_give_the_same_value():
    z = torch.randn(6, 5, 4, 8, dtype=torch.float64)  # [B1, B2, T, D]
    a = SIGRegLoss("residual", num_directions=16, seed=9)(latent=z)[1]
    b = SIGRegLoss("residual", num_directions=16, seed=9)(latent=z.reshape(30, 4, 8))[1]
    torch.testing.assert_close(a, b, rtol=1e-12, atol=0)
    td = TensorDict({keys.LATENT: z}, batch_size=[6, 5, 4])
    c = SIGRegLoss("residual", num_directions=16, seed=9)(td)["sigreg"]
    torch.testing.assert_close(a, c, rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="time axis"):
        SIGRegLoss(num_directions=4)(latent=torch.randn(8, 3))


def test_set_keys_reads_the_renamed_key():
    loss = SIGRegLoss(num_directions=8, seed=0)
    loss.set_keys(latent=("wm", "z"))
    assert loss.in_keys == [("wm", "z")]
    td = TensorDict({"wm": {"z": torch.randn(16, 4, 3)}}, batch_size=[16, 4])
    assert loss(td)["sigreg"] > 0


def test_direction_stream_is_reproducible_and_survives_state_dict():
    loss = SIGRegLoss(num_directions=8, seed=11)
    a0, a1 = loss.draw_directions(5), loss.draw_directions(5)
    assert loss.step == 2 and not torch.equal(a0, a1)
    torch.testing.assert_close(a0, sample_directions(5, 8, seed=11, step=0))
    torch.testing.assert_close(a0.norm(dim=0), torch.ones(8))
    state = loss.state_dict()
    resumed = SIGRegLoss(num_directions=8)  # another (random) seed until the state is loaded
    resumed.load_state_dict(state)
    assert (resumed.seed, resumed.step) == (11, 2)
    torch.testing.assert_close(resumed.draw_directions(5), loss.draw_directions(5))
    loss.set_step(0)
    torch.testing.assert_close(loss.draw_directions(5), a0)
    torch.manual_seed(0)
    s1 = SIGRegLoss().seed
    torch.manual_seed(0)
    assert SIGRegLoss().seed == s1  # seed=None follows torch's global RNG


def test_residual_is_centred_in_fp32_under_bf16():
    # Issue 11: under bf16 autocast the latent arrives in bf16; centring it in bf16 rounds the mean
    # and the difference, which for a large persistent part z_bar is a large part of r.
    from tclewm_rl.losses import SIGRegLoss, temporal_residual

    g = torch.Generator().manual_seed(0)
    z = (50 + torch.randn(64, 1, 8, generator=g) + 0.3 * torch.randn(64, 4, 8, generator=g)).bfloat16()
    loss = SIGRegLoss("residual", window=4, num_directions=16, seed=0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        x = loss.target_samples(z)  # [T, N, D]
    assert x.dtype == torch.float32
    ref = temporal_residual(z.double(), 4).transpose(0, 1)
    torch.testing.assert_close(x.double(), ref, rtol=0, atol=1e-5)
