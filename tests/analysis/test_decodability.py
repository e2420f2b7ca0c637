"""Linear decodability: a linear map of the state decodes with Pearson ~ 1, noise does not."""

import numpy as np
import pytest

from tclewm_rl.analysis import (
    ORDERS,
    decodability_table,
    linear_decodability,
    pearson_per_dim,
    split_episodes,
    temporal_difference,
)


def dataset(rng, n_tasks=3, eps_per_task=10, length=60, state_dim=4):
    task = np.repeat(np.arange(n_tasks), eps_per_task * length)
    episode = np.repeat(np.arange(n_tasks * eps_per_task), length)
    step = np.tile(np.arange(length), n_tasks * eps_per_task)
    # Smooth random-walk states with random accelerations: all three orders carry signal.
    acc = rng.normal(size=(len(step), state_dim))
    state = np.zeros_like(acc)
    for e in range(n_tasks * eps_per_task):
        sl = slice(e * length, (e + 1) * length)
        state[sl] = np.cumsum(np.cumsum(acc[sl], axis=0) * 0.1, axis=0) + rng.normal(size=state_dim)
    return state, task, episode, step


@pytest.mark.parametrize("order", [0, 1, 2])
def test_linear_map_of_state_decodes_with_pearson_one(order):
    rng = np.random.default_rng(order)
    state, task, episode, step = dataset(rng)
    z = state @ rng.normal(size=(4, 16)) + 5.0  # D = 16 > 4, full column rank
    res = linear_decodability(z, state, task, episode, step, order=order)
    assert res.pearson > 0.999, res
    assert set(res.per_task) == {0, 1, 2} and res.per_dim.shape == (4,)
    assert res.n_test > 0 and 0.1 < res.n_test / (res.n_fit + res.n_test) < 0.3


def test_independent_latent_does_not_decode():
    rng = np.random.default_rng(5)
    state, task, episode, step = dataset(rng)
    z = rng.normal(size=(len(step), 16))
    for order in (0, 1):
        assert abs(linear_decodability(z, state, task, episode, step, order=order).pearson) < 0.2


def test_partial_information_decodes_partially():
    # The latent sees the state through noise of equal variance per dim: Pearson well between 0 and 1.
    rng = np.random.default_rng(6)
    state, task, episode, step = dataset(rng)
    zs = (state - state.mean(0)) / state.std(0)
    z = np.hstack([zs + rng.normal(size=zs.shape), rng.normal(size=(len(step), 4))])
    p = linear_decodability(z, state, task, episode, step).pearson
    assert 0.3 < p < 0.95


def test_scale_invariance_from_zscoring():
    rng = np.random.default_rng(7)
    state, task, episode, step = dataset(rng)
    z = state @ rng.normal(size=(4, 6)) + rng.normal(size=(len(step), 6))
    a = linear_decodability(z, state, task, episode, step).pearson
    b = linear_decodability(z * 1e3 + 7.0, state * 1e-2, task, episode, step).pearson
    assert a == pytest.approx(b, abs=1e-6)


def test_split_holds_out_whole_episodes_per_task():
    task = np.repeat([0, 1], 10)
    episode = np.arange(20)
    splits = split_episodes(task, episode, test_fraction=0.2, seed=3)
    for t, (fit, test) in splits.items():
        assert len(test) == 2 and len(fit) == 8 and not set(fit) & set(test)
        assert set(fit) | set(test) == set(episode[task == t])
    again = split_episodes(task, episode, test_fraction=0.2, seed=3)
    assert all(np.array_equal(splits[t][1], again[t][1]) for t in splits)


def test_differences_never_cross_episodes():
    x = np.array([0.0, 1.0, 2.0, 100.0, 101.0, 102.0])
    episode, step = np.array([0, 0, 0, 1, 1, 1]), np.array([0, 1, 2, 0, 1, 2])
    d1, rows = temporal_difference(x, episode, step, 1)
    assert d1.tolist() == [1.0, 1.0, 1.0, 1.0] and rows.tolist() == [0, 1, 3, 4]
    d2, _ = temporal_difference(x, episode, step, 2)
    assert d2.tolist() == [0.0, 0.0]


def test_pearson_constant_column_is_nan():
    r = pearson_per_dim(np.array([[1.0, 3.0], [2.0, 3.0], [3.0, 3.0]]), np.array([[1.0, 0], [2, 1], [4, 0]]))
    assert r[0] > 0.9 and np.isnan(r[1])


def test_table_over_targets_and_orders():
    rng = np.random.default_rng(8)
    state, task, episode, step = dataset(rng, n_tasks=2, eps_per_task=5, length=30)
    z = state @ rng.normal(size=(4, 8))
    table = decodability_table(z, {"ee": state[:, :3], "gripper": state[:, 3:]}, task, episode, step)
    assert set(table) == {"ee", "gripper"} and all(set(v) == set(ORDERS) for v in table.values())
    assert min(v for row in table.values() for v in row.values()) > 0.99
    with pytest.raises(ValueError, match="unknown orders"):
        decodability_table(z, {"ee": state}, task, episode, step, orders=("jerk",))
