"""Monte Carlo analysis: paired draws, the factorised EP equals epps_pulley, Fig. 2(b) properties,
and the location of the minimum."""

import math

import numpy as np
import pytest
import torch

from tclewm_rl.analysis import MonteCarloConfig, ep_curve, ep_grid, mc_samples, run_monte_carlo, sample_draws
from tclewm_rl.losses.sigreg import ep_null_mean, epps_pulley, temporal_residual


def small_cfg(**kw):
    base = dict(n_layouts=6, n_batches=3, var_c=(0.0, 2.0, 0.5), var_eps=(0.05, 1.3, 0.25))
    base.update(kw)
    return MonteCarloConfig(**base)


def test_paper_grid_and_protocol_defaults():
    cfg = MonteCarloConfig()
    assert (cfg.n_components, cfg.n_samples, cfg.window, cfg.n_layouts, cfg.n_batches) == (
        10,
        128,
        4,
        400,
        20,
    )
    assert cfg.var_c_grid[0] == 0.0 and cfg.var_c_grid[-1] == 4.2 and len(cfg.var_c_grid) == 43
    assert cfg.var_eps_grid[0] == 0.05 and cfg.var_eps_grid[-1] == 2.5 and len(cfg.var_eps_grid) == 50
    assert 1.3 in cfg.var_eps_grid and cfg.lam == 0.09


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(window=1), "window=1"),
        (dict(n_samples=126), "multiple of window"),
        (dict(var_c=(-1.0, 1.0, 0.5)), "var_c"),
        (dict(var_eps=(0.0, 1.0, 0.5)), "var_eps"),
        (dict(n_layouts=0), "n_layouts=0"),
    ],
)
def test_config_rejects_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        MonteCarloConfig(**kw)


def test_draws_follow_the_protocol():
    cfg = small_cfg()
    d = sample_draws(cfg)
    m, r, n = d.shape
    assert (m, r, n) == (6, 3, 128)
    # Centres: zero mean, unit variance (1/K sum mu^2 = 1) per layout, values distinct.
    torch.testing.assert_close(d.centres.mean(-1), torch.zeros(m), atol=1e-6, rtol=0)
    torch.testing.assert_close(d.centres.pow(2).mean(-1), torch.ones(m), atol=1e-5, rtol=0)
    # One component per window of W samples.
    w = d.assign.reshape(m, r, n // cfg.window, cfg.window)
    assert bool((w == w[..., :1]).all())
    assert int(d.assign.max()) < cfg.n_components
    # Sample = sqrt(v_c) * (its window's centre) + sqrt(v_eps) * xi.
    x = mc_samples(d, 2.0, 0.5)
    expect = math.sqrt(2.0) * d.centres[torch.arange(m)[:, None, None], d.assign] + math.sqrt(0.5) * d.xi
    torch.testing.assert_close(x, expect)


def test_paired_design_reuses_the_same_draws_at_every_cell():
    d = sample_draws(small_cfg())
    mu = mc_samples(d, 1.0, 1e-30)  # the assigned centres alone
    for vc, ve in [(0.0, 0.3), (0.7, 1.3), (4.2, 2.5)]:
        x = mc_samples(d, vc, ve)
        xi = (x - math.sqrt(vc) * mu) / math.sqrt(ve)
        torch.testing.assert_close(xi, d.xi, atol=1e-4, rtol=0)  # same Gaussian draws
    # Same seed -> same draws; another seed -> different ones.
    d2 = sample_draws(small_cfg())
    assert (
        torch.equal(d.xi, d2.xi) and torch.equal(d.assign, d2.assign) and torch.equal(d.centres, d2.centres)
    )
    assert not torch.equal(d.xi, sample_draws(small_cfg(seed=1)).xi)


def test_factorized_grid_equals_epps_pulley_on_every_cell():
    cfg = small_cfg()
    d = sample_draws(cfg)
    fast = ep_grid(d, cfg.var_c_grid, cfg.var_eps_grid, chunk=7)  # chunk not dividing M*R
    slow = ep_grid(d, cfg.var_c_grid, cfg.var_eps_grid, method="direct")
    torch.testing.assert_close(fast, slow, rtol=1e-4, atol=1e-4)
    # And "direct" is literally epps_pulley on the [N, M*R] sample matrix.
    x = mc_samples(d, cfg.var_c_grid[1], cfg.var_eps_grid[2]).reshape(-1, cfg.n_samples).T
    torch.testing.assert_close(slow[1, 2], epps_pulley(x).mean())


def test_ep_of_standard_normal_samples_sits_at_its_null_value():
    # v_c = 0, v_eps = 1: x ~ N(0, 1) i.i.d., so mean EP over 400 batches ~ ep_null_mean().
    d = sample_draws(small_cfg(n_layouts=40, n_batches=10))
    ep = float(ep_curve(d, [0.0], 1.0)[0])
    assert abs(ep - ep_null_mean()) < 0.15, ep


def test_fig_b_residual_is_flat_and_latent_grows():
    cfg = small_cfg(var_c=(0.0, 4.2, 0.6))
    d = sample_draws(cfg)
    lat = ep_curve(d, cfg.var_c_grid, 1.30)
    res = ep_curve(d, cfg.var_c_grid, 1.30, residual=True, window=4)
    d_lat, d_res = lat - lat[0], res - res[0]
    assert float(d_res.abs().max()) < 1e-3  # centring removes the window-shared centre exactly
    assert bool((torch.diff(d_lat) > 0).all()) and float(d_lat[-1]) > 10.0
    # The residual is the project's temporal_residual of x: its variance is (W-1)/W * v_eps.
    x = mc_samples(d, 2.0, 1.30).reshape(-1, cfg.n_samples).T
    r = temporal_residual(x, 4)
    assert abs(float(r.pow(2).mean()) - 0.75 * 1.30) < 0.05


def test_run_monte_carlo_minimum_matches_the_paper():
    # Paper (Sec. 3.2): "a clear minimum around var(c) ~ 0.6 and var(eps) ~ 0.2". M = 20 keeps it fast.
    res = run_monte_carlo(MonteCarloConfig(n_layouts=20, n_batches=20))
    assert 0.4 <= res.argmin_var_c <= 0.8 and 0.1 <= res.argmin_var_eps <= 0.3
    assert res.crosscheck_max_abs < 1e-3
    i, j = res.var_c.index(res.argmin_var_c), res.var_eps.index(res.argmin_var_eps)
    assert float(res.loss[i, j]) == pytest.approx(res.min_loss) == float(res.loss.min())
    # Loss definition: v_eps + 0.09 EP.
    torch.testing.assert_close(res.loss, torch.tensor(res.var_eps)[None] + 0.09 * res.ep)
    # Fig. 2(b) curve at v_eps = 1.30 is the heat map's column there.
    col = res.var_eps.index(1.3)
    np.testing.assert_allclose(res.ep_latent_b.numpy(), res.ep[:, col].numpy(), rtol=1e-4, atol=1e-4)
    js = res.to_json()
    assert js["argmin"] == {"var_c": res.argmin_var_c, "var_eps": res.argmin_var_eps}
    assert set(js["fig_b"]) >= {"var_c", "delta_ep_latent", "delta_ep_residual"}
    assert len(js["grid"]["loss"]) == 43 and len(js["grid"]["loss"][0]) == 50


@pytest.mark.slow
def test_full_protocol_minimum():
    # The paper's full protocol (M = 400, R = 20): ~30 s on one core with the factorized evaluator.
    res = run_monte_carlo(MonteCarloConfig())
    assert 0.5 <= res.argmin_var_c <= 0.7 and 0.1 <= res.argmin_var_eps <= 0.25
    assert res.crosscheck_max_abs < 1e-3 and float(res.delta_ep_residual.abs().max()) < 1e-3
