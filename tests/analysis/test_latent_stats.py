"""EP of the full latent and latent norms."""

import numpy as np
import pytest
import torch

from tclewm_rl.analysis import latent_ep, latent_norms
from tclewm_rl.losses.sigreg import ep_null_mean


def test_ep_of_standard_normal_sits_at_its_null_value():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(2000, 32, generator=g)
    res = latent_ep(z, num_proj=256)
    assert res.statistic == pytest.approx(ep_null_mean(), rel=0.15)
    assert res.loss == pytest.approx(res.null_loss, rel=0.15)
    assert res.loss * res.n_samples == pytest.approx(res.statistic, rel=1e-5)
    assert res.per_direction.shape == (256,) and res.n_samples == 2000


def test_non_gaussian_latents_score_far_above_null():
    rng = np.random.default_rng(1)
    n, d = 2000, 32
    gauss = latent_ep(rng.normal(size=(n, d)), num_proj=128).loss
    scaled = latent_ep(3.0 * rng.normal(size=(n, d)), num_proj=128).loss  # wrong scale
    modes = rng.integers(0, 2, size=(n, 1)) * 6.0 - 3.0  # two clusters along one direction
    bimodal = latent_ep(rng.normal(size=(n, d)) + modes * np.eye(d)[0], num_proj=128).loss
    collapsed = latent_ep(np.zeros((n, d)), num_proj=16).loss
    assert gauss < 2 * ep_null_mean() / n
    assert scaled > 20 * gauss and bimodal > 2 * gauss and collapsed > 100 * gauss


def test_ep_is_seeded_and_subsamples():
    rng = np.random.default_rng(2)
    z = rng.normal(size=(500, 8)) ** 2
    a, b = latent_ep(z, num_proj=32, seed=4), latent_ep(z, num_proj=32, seed=4)
    assert a.loss == b.loss and a.loss != latent_ep(z, num_proj=32, seed=5).loss
    assert latent_ep(z, num_proj=8, max_samples=100).n_samples == 100
    # Chunking over directions does not change the numbers.
    assert latent_ep(z, num_proj=32, seed=4, proj_chunk=5).loss == pytest.approx(a.loss, rel=1e-5)
    with pytest.raises(ValueError, match=r"\[N >= 2, D\]"):
        latent_ep(np.zeros(5))


def test_norms_of_isotropic_gaussian_concentrate_near_one():
    rng = np.random.default_rng(3)
    dim_norm, mean_norm = latent_norms(rng.normal(size=(3000, 256)))
    assert abs(dim_norm.mean() - 1.0) < 0.01 and dim_norm.std() < 0.06
    assert mean_norm.mean() == pytest.approx(1.0)
    dim2, mean2 = latent_norms(torch.as_tensor(rng.normal(size=(3000, 256)) * 5.0))
    assert abs(dim2.mean() - 5.0) < 0.05 and mean2.mean() == pytest.approx(1.0)  # scale removed


def test_batchwise_ep_has_the_per_batch_floor():
    # Batches of 256 N(0, I) frames: loss ~ ep_null_mean() / 256 = 0.41e-2.
    g = torch.Generator().manual_seed(1)
    res = latent_ep(torch.randn(256 * 16, 8, generator=g), num_proj=64, batch_size=256)
    assert res.n_samples == 256 and res.null_loss == pytest.approx(ep_null_mean() / 256)
    assert res.loss == pytest.approx(res.null_loss, rel=0.1)
    assert round(100 * res.null_loss, 2) == 0.41
    with pytest.raises(ValueError, match="batch_size=1"):
        latent_ep(torch.zeros(10, 2), batch_size=1)
