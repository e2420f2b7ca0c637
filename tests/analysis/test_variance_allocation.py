"""Variance allocation over windows of 4 frames."""

import numpy as np
import pytest
import torch

from tclewm_rl.analysis import episode_indices, normalized_progress, variance_allocation, window_decomposition


def frames(n_eps=6, length=40):
    episode = np.repeat(np.arange(n_eps), length)
    step = np.tile(np.arange(length), n_eps)
    return episode, step


def test_per_window_constant_has_zero_residual_variance():
    rng = np.random.default_rng(0)
    episode, step = frames()
    z = np.repeat(rng.normal(size=(len(step) // 4, 5)), 4, axis=0) * 3.0  # constant over windows of 4
    va = variance_allocation(z, episode, step)
    assert va.var_residual == pytest.approx(0.0, abs=1e-20)
    assert va.var_mean == pytest.approx(va.var_total) and va.var_mean > 5.0
    assert va.n_windows == len(step) // 4


def test_iid_noise_splits_by_the_finite_window_formula():
    # var(zbar) = v/W, var(r) = (W-1)/W v for i.i.d. frames (appendix, eq. finite-window conversion).
    rng = np.random.default_rng(1)
    episode, step = frames(n_eps=50, length=200)
    z = rng.normal(size=(len(step), 16)) * 2.0  # v = 4
    va = variance_allocation(z, episode, step)
    assert va.var_mean == pytest.approx(1.0, abs=0.05) and va.var_residual == pytest.approx(3.0, abs=0.05)
    assert va.residual_share == pytest.approx(0.75, abs=0.01)
    v_c, v_eps = va.to_mc_coordinates()
    assert v_c == pytest.approx(0.0, abs=0.06) and v_eps == pytest.approx(4.0, abs=0.07)


def test_total_variance_decomposes_and_order_does_not_matter():
    rng = np.random.default_rng(2)
    episode, step = frames(n_eps=5, length=42)  # 42 = 10 windows + 2 dropped frames per episode
    z = np.cumsum(rng.normal(size=(len(step), 3)), axis=0)
    va = variance_allocation(z, episode, step)
    assert va.var_mean + va.var_residual == pytest.approx(va.var_total)
    assert va.n_windows == 5 * 10
    perm = rng.permutation(len(step))
    va2 = variance_allocation(torch.as_tensor(z[perm]), episode[perm], step[perm])
    assert va2.var_mean == pytest.approx(va.var_mean) and va2.var_residual == pytest.approx(va.var_residual)


def test_windows_never_cross_episodes():
    # Each episode constant but different: windows inside an episode see no variation.
    episode, step = frames(n_eps=4, length=10)  # 10 frames: 2 windows + 2 dropped
    z = episode[:, None].astype(float) * np.ones((1, 2))
    zbar, r, rows = window_decomposition(z, episode, step)
    assert np.abs(r).max() == 0.0 and len(rows) == 4 * 8
    assert set(np.unique(episode[rows])) == {0, 1, 2, 3}


def test_frame_skip_windows():
    # z_t depends on (t mod 2, t // 8): constant on windows {8j+p, 8j+p+2, 8j+p+4, 8j+p+6}.
    episode, step = frames(n_eps=2, length=32)
    z = ((step % 2) * 10.0 + step // 8)[:, None]
    assert variance_allocation(z, episode, step, frame_skip=2).var_residual == pytest.approx(0.0, abs=1e-20)
    assert variance_allocation(z, episode, step, frame_skip=1).var_residual > 1.0


def test_bookkeeping_helpers():
    assert [i.tolist() for i in episode_indices([5, 5, 2], [1, 0, 0])] == [[2], [1, 0]]
    p = normalized_progress([0, 0, 0, 0, 1], [3, 2, 1, 0, 0])
    assert p.tolist() == [1.0, 2 / 3, 1 / 3, 0.0, 0.0]


@pytest.mark.parametrize(
    "kw, match",
    [(dict(window=1), "window=1"), (dict(frame_skip=0), "frame_skip=0")],
)
def test_errors(kw, match):
    episode, step = frames()
    with pytest.raises(ValueError, match=match):
        variance_allocation(np.zeros((len(step), 2)), episode, step, **kw)


def test_length_mismatch_and_too_short():
    episode, step = frames()
    with pytest.raises(ValueError, match="entries but there are"):
        variance_allocation(np.zeros((len(step), 2)), episode[:-1], step[:-1])
    with pytest.raises(ValueError, match="no episode has 4 frames"):
        variance_allocation(np.zeros((3, 2)), [0, 0, 0], [0, 1, 2])
