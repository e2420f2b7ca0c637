"""Content attribution: sequential ANOVA recovers planted shares."""

import numpy as np
import pytest

from tclewm_rl.analysis import FACTORS, content_attribution, progress_stage, sequential_anova


def design(n_tasks=5, eps_per_task=12, length=50):
    task = np.repeat(np.arange(n_tasks), eps_per_task * length)
    episode = np.repeat(np.arange(n_tasks * eps_per_task), length)
    step = np.tile(np.arange(length), n_tasks * eps_per_task)
    return task, episode, step


def planted(rng, task, episode, step, scales=(2.0, 1.0, 0.5), noise=0.0):
    """Orthogonal components: task offsets, task-specific stage profile (zero-mean per task),
    episode offsets (zero-mean within task), i.i.d. noise."""
    stage = progress_stage(episode, step, 10)
    n_tasks, n_eps = task.max() + 1, episode.max() + 1
    t_eff = rng.normal(size=n_tasks)
    s_eff = rng.normal(size=(n_tasks, 10))
    s_eff -= s_eff.mean(axis=1, keepdims=True)
    e_eff = rng.normal(size=n_eps)
    ep_task = np.array([task[episode == e][0] for e in range(n_eps)])
    for t in range(n_tasks):
        e_eff[ep_task == t] -= e_eff[ep_task == t].mean()
    comps = [scales[0] * t_eff[task], scales[1] * s_eff[task, stage], scales[2] * e_eff[episode]]
    comps = [c - c.mean() for c in comps]
    comps.append(noise * rng.normal(size=len(task)))
    return comps


def test_stages_are_ordered_and_balanced():
    task, episode, step = design(n_tasks=1, eps_per_task=2, length=50)
    stage = progress_stage(episode, step, 10)
    assert np.all(np.diff(stage[:50]) >= 0) and stage.min() == 0 and stage.max() == 9
    assert np.bincount(stage[:50]).tolist() == [5] * 10


def test_noise_free_planted_shares_are_exact():
    rng = np.random.default_rng(0)
    task, episode, step = design()
    comps = planted(rng, task, episode, step)
    y = sum(comps)
    ss = np.array([(c**2).sum() for c in comps[:3]])
    expect = np.append(ss / ss.sum(), 0.0)
    shares = sequential_anova(y, task, progress_stage(episode, step), episode)[0]
    np.testing.assert_allclose(shares, expect, atol=1e-9)


def test_noisy_planted_shares_are_recovered():
    rng = np.random.default_rng(1)
    task, episode, step = design()
    comps = planted(rng, task, episode, step, noise=0.7)
    y = sum(comps)
    total = ((y - y.mean()) ** 2).sum()
    expect = np.array([(c**2).sum() / total for c in comps])
    shares = sequential_anova(y, task, progress_stage(episode, step), episode)[0]
    np.testing.assert_allclose(shares, expect, atol=0.02)
    assert shares.sum() == pytest.approx(1.0)


def test_order_gives_progress_variation_to_progress_not_trajectory():
    # A latent equal to normalised progress: every episode differs only through progress.
    task, episode, step = design(n_tasks=2, eps_per_task=6, length=37)
    progress_y = step / 36.0
    shares = sequential_anova(progress_y, task, progress_stage(episode, step), episode)[0]
    assert shares[1] > 0.95 and shares[2] < 1e-9 and shares[0] < 1e-9


def test_content_attribution_weights_components_by_explained_variance():
    # Factors planted along random orthonormal directions in D = 6 (<= 8 kept components): the
    # weighted shares equal the planted fractions of total variance, whatever the rotation.
    rng = np.random.default_rng(2)
    task, episode, step = design()
    q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    # two latent dimensions per factor, with different scales
    comps_a = planted(rng, task, episode, step, scales=(3.0, 1.0, 0.6))
    comps_b = planted(rng, task, episode, step, scales=(1.0, 2.0, 1.2))
    z_raw = np.stack(comps_a[:3] + comps_b[:3], axis=1)  # columns: pure factors
    z = z_raw @ q.T
    ss = (z_raw**2).sum(axis=0)
    expect = np.array([ss[0] + ss[3], ss[1] + ss[4], ss[2] + ss[5]]) / ss.sum()
    res = content_attribution(z, task, episode, step)
    got = np.array([res.shares[f] for f in FACTORS[:3]])
    np.testing.assert_allclose(got, expect, atol=1e-6)
    assert res.per_component.shape == (6, 4) and res.explained_variance_ratio.sum() == pytest.approx(1.0)
    assert sum(res.shares.values()) == pytest.approx(1.0)


def test_content_attribution_keeps_eight_components():
    rng = np.random.default_rng(3)
    task, episode, step = design(n_tasks=3, eps_per_task=4, length=20)
    res = content_attribution(rng.normal(size=(len(step), 20)), task, episode, step)
    assert res.per_component.shape == (8, 4) and len(res.explained_variance_ratio) == 8
    assert res.shares["unexplained"] > 0.5  # pure noise is mostly unexplained


def test_the_remainder_is_called_unexplained_and_is_not_the_window_residual():
    # The share that task, progress and trajectory leave is "unexplained" (it was "residual").
    assert FACTORS == ("task", "progress", "trajectory", "unexplained")
    task, episode, step = design(n_tasks=2, eps_per_task=6, length=40)
    # A latent constant within each window of W = 4 frames, with an episode-specific random value
    # per window: its within-window residual r = z - mean_W z is exactly 0, while no task, (task,
    # stage) cell or episode offset explains it, so nearly all of it is "unexplained".
    rng = np.random.default_rng(4)
    z = np.repeat(rng.normal(size=(len(step) // 4, 2)), 4, axis=0)  # [N, 2]
    res = content_attribution(z, task, episode, step)
    assert list(res.shares) == list(FACTORS) and "residual" not in res.shares
    r = z.reshape(-1, 4, 2) - z.reshape(-1, 4, 2).mean(axis=1, keepdims=True)  # 40-frame episodes
    assert np.abs(r).max() == 0.0
    assert res.shares["unexplained"] > 0.6


def test_rejects_misaligned_inputs():
    task, episode, step = design(n_tasks=2, eps_per_task=2, length=10)
    with pytest.raises(ValueError, match="entries but there are"):
        sequential_anova(np.zeros(len(step)), task[:-1], step, episode)
