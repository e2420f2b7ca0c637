"""Linear decodability of robot state and dynamics from frozen latents (paper Fig. 3(c);
appendix "Linear decodability of robot state and dynamics").

Per task, 20 % of whole episodes are held out. A ridge regression (lambda = 0.1) on z-scored inputs
and targets (fitting-split statistics) maps

- state:        z_t                          -> s_t
- velocity:     z_{t+1} - z_t                -> s_{t+1} - s_t
- acceleration: z_{t+2} - 2 z_{t+1} + z_t    -> s_{t+2} - 2 s_{t+1} + s_t

(differences never cross episodes). The score is the Pearson correlation on the held-out episodes,
per output dimension, averaged over dimensions, then over tasks.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from tclewm_rl.analysis.variance import _check_frames, as_numpy, episode_indices

__all__ = [
    "ORDERS",
    "temporal_difference",
    "split_episodes",
    "pearson_per_dim",
    "Decodability",
    "linear_decodability",
    "decodability_table",
]

ORDERS = {"state": 0, "velocity": 1, "acceleration": 2}


def temporal_difference(x, episode, step, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Order-``order`` forward differences of ``x`` within each episode.

    Args:
        x: [N, ...] per-frame values; episode, step: [N].
        order: 0 (values), 1 (first differences) or 2 (second differences).

    Returns:
        ``(dx, rows)``: dx [M, ...] and the row index of each difference's first frame.

    Examples:
        >>> dx, rows = temporal_difference(np.array([0.0, 1.0, 4.0, 9.0]), [0, 0, 0, 0], [0, 1, 2, 3], 2)
        >>> dx.tolist(), rows.tolist()
        ([2.0, 2.0], [0, 1])
    """
    if order not in (0, 1, 2):
        raise ValueError(f"{order=} must be 0 (state), 1 (velocity) or 2 (acceleration)")
    x = as_numpy(x, np.float64)
    out, rows = [], []
    for idx in episode_indices(episode, step):
        if len(idx) <= order:
            continue
        out.append(np.diff(x[idx], n=order, axis=0) if order else x[idx])
        rows.append(idx[: len(idx) - order])
    if not out:
        raise ValueError(f"no episode has more than {order} frames; cannot take order-{order} differences")
    return np.concatenate(out), np.concatenate(rows)


def split_episodes(task, episode, *, test_fraction: float = 0.2, seed: int = 0) -> dict[int, tuple]:
    """Per task, a seeded split of whole episodes into (fit, held-out) id arrays.

    At least one episode goes to each side; tasks with a single episode are skipped.

    Examples:
        >>> s = split_episodes(np.repeat([0, 1], 5), np.arange(10))
        >>> [(len(a), len(b)) for a, b in s.values()]
        [(4, 1), (4, 1)]
    """
    if not 0 < test_fraction < 1:
        raise ValueError(f"{test_fraction=} must be in (0, 1)")
    task, episode = as_numpy(task), as_numpy(episode)
    rng = np.random.default_rng(seed)
    splits = {}
    for t in np.unique(task):
        eps = np.unique(episode[task == t])
        if len(eps) < 2:
            continue
        eps = rng.permutation(eps)
        n_test = min(max(1, int(round(test_fraction * len(eps)))), len(eps) - 1)
        splits[int(t)] = (np.sort(eps[n_test:]), np.sort(eps[:n_test]))
    return splits


def pearson_per_dim(y_true, y_pred) -> np.ndarray:
    """Pearson correlation per column [K]; NaN where either column is constant.

    Examples:
        >>> y, pred = np.array([[1.0, 2], [2, 1], [3, 5]]), np.array([[2.0, 0], [4, 0], [6, 1]])
        >>> pearson_per_dim(y, pred).round(3).tolist()
        [1.0, 0.971]
    """
    a = as_numpy(y_true, np.float64)
    b = as_numpy(y_pred, np.float64)
    a = a - a.mean(axis=0)
    b = b - b.mean(axis=0)
    den = np.sqrt((a**2).sum(axis=0) * (b**2).sum(axis=0))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (a * b).sum(axis=0) / den
    return np.where(den > 1e-12, r, np.nan)


def _zscore_fit(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mu, sd = x.mean(axis=0), x.std(axis=0)
    return mu, np.where(sd > 1e-12, sd, 1.0)  # constant columns: centre only


@dataclass
class Decodability:
    """Result of :func:`linear_decodability`.

    Attributes:
        pearson: mean over tasks of the per-task, dimension-averaged held-out Pearson correlation.
        per_task: task id -> dimension-averaged Pearson.
        per_dim: [K] Pearson per output dimension, averaged over tasks (NaN: constant everywhere).
        n_fit, n_test: samples in the fitting and held-out splits, summed over tasks.
    """

    pearson: float
    per_task: dict[int, float]
    per_dim: np.ndarray
    n_fit: int
    n_test: int


def linear_decodability(
    z,
    target,
    task,
    episode,
    step,
    *,
    order: int = 0,
    test_fraction: float = 0.2,
    alpha: float = 0.1,
    seed: int = 0,
) -> Decodability:
    """Held-out linear decodability of ``target`` (order 0/1/2) from ``z`` (same order).

    Args:
        z: latents [N, D]; target: [N, K] or [N] robot quantity (e.g. ee_pos, gripper_qpos, joints).
        task, episode, step: [N] (see :mod:`tclewm_rl.analysis.variance`).
        order: 0 state, 1 velocity, 2 acceleration (see :data:`ORDERS`).
        test_fraction: share of each task's episodes held out.
        alpha: ridge coefficient lambda (sklearn ``Ridge(alpha)``, on z-scored data).
        seed: episode-split seed.

    Examples:
        >>> rng = np.random.default_rng(0)
        >>> s = np.cumsum(rng.normal(size=(400, 3)), 0); z = s @ rng.normal(size=(3, 8))
        >>> ep = np.repeat(np.arange(10), 40); step = np.tile(np.arange(40), 10)
        >>> res = linear_decodability(z, s, np.zeros(400, int), ep, step)
        >>> res.pearson > 0.999
        True
    """
    from sklearn.linear_model import Ridge

    z = as_numpy(z, np.float64)
    y = as_numpy(target, np.float64)
    y = y[:, None] if y.ndim == 1 else y
    task, episode, step = as_numpy(task), as_numpy(episode), as_numpy(step)
    _check_frames(z, target=y[:, 0], task=task, episode=episode, step=step)
    if alpha < 0:
        raise ValueError(f"{alpha=} must be >= 0")
    dz, rows = temporal_difference(z, episode, step, order)
    dy, _ = temporal_difference(y, episode, step, order)
    ep_rows, task_rows = episode[rows], task[rows]
    splits = split_episodes(task, episode, test_fraction=test_fraction, seed=seed)
    if not splits:
        raise ValueError("every task has a single episode; decodability needs >= 2 episodes per task")
    per_task, per_dim, n_fit, n_test = {}, [], 0, 0
    for t, (fit_eps, test_eps) in splits.items():
        fit = (task_rows == t) & np.isin(ep_rows, fit_eps)
        test = (task_rows == t) & np.isin(ep_rows, test_eps)
        if fit.sum() < 2 or test.sum() < 2:
            continue
        mx, sx = _zscore_fit(dz[fit])
        my, sy = _zscore_fit(dy[fit])
        model = Ridge(alpha=alpha).fit((dz[fit] - mx) / sx, (dy[fit] - my) / sy)
        pred = model.predict((dz[test] - mx) / sx).reshape(-1, dy.shape[1])
        r = pearson_per_dim((dy[test] - my) / sy, pred)
        per_dim.append(r)
        per_task[t] = float(np.nanmean(r)) if np.isfinite(r).any() else float("nan")
        n_fit, n_test = n_fit + int(fit.sum()), n_test + int(test.sum())
    if not per_task:
        raise ValueError(f"no task had >= 2 fitting and held-out samples at order {order}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: constant target dims
        dims = np.nanmean(np.stack(per_dim), axis=0)
    vals = np.array(list(per_task.values()))
    return Decodability(
        pearson=float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan"),
        per_task=per_task,
        per_dim=dims,
        n_fit=n_fit,
        n_test=n_test,
    )


def decodability_table(
    z, targets: Mapping[str, object], task, episode, step, *, orders=tuple(ORDERS), **kw
) -> dict[str, dict[str, float]]:
    """:func:`linear_decodability` for every named target and order.

    Args:
        targets: name -> [N, K] array, e.g. ``{"ee": ee_pos, "gripper": gripper_qpos, "joints": joint_pos}``.
        orders: names from :data:`ORDERS`.
        **kw: passed on (test_fraction, alpha, seed).

    Returns:
        ``{target_name: {order_name: pearson}}``.
    """
    bad = [o for o in orders if o not in ORDERS]
    if bad:
        raise ValueError(f"unknown orders {bad}; choose from {list(ORDERS)}")
    return {
        name: {
            o: linear_decodability(z, y, task, episode, step, order=ORDERS[o], **kw).pearson for o in orders
        }
        for name, y in targets.items()
    }
