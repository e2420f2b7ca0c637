"""Frame bookkeeping shared by the representation analyses, and the empirical variance allocation.

Input convention (all analyses): one row per frame, in any order,

- ``z``: latents [N, D] (numpy array or torch tensor; cast to float64 numpy),
- ``episode``: [N] integer trajectory ids (unique across tasks),
- ``step``: [N] integer step index within the episode (frames are ordered by it),
- ``task``: [N] integer task ids (where a function needs them).

Frames of one episode are assumed to be consecutive steps (no gaps); the functions sort by
``(episode, step)`` themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "as_numpy",
    "episode_indices",
    "normalized_progress",
    "window_decomposition",
    "VarianceAllocation",
    "variance_allocation",
]


def as_numpy(x, dtype=None) -> np.ndarray:
    """numpy view of an array-like or torch tensor (detached, on CPU)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _check_frames(z: np.ndarray | None, **ids: np.ndarray) -> int:
    n = None if z is None else z.shape[0]
    if z is not None and z.ndim != 2:
        raise ValueError(f"latents must be [N, D]; got shape {z.shape}. Flatten leading dims first.")
    for name, v in ids.items():
        if v.ndim != 1:
            raise ValueError(f"{name} must be [N] (one id per frame); got shape {v.shape}")
        if n is None:
            n = v.shape[0]
        if v.shape[0] != n:
            raise ValueError(f"{name} has {v.shape[0]} entries but there are {n} frames; pass one per frame")
    return n


def episode_indices(episode, step) -> list[np.ndarray]:
    """Row indices of every episode, ordered by step (episodes in increasing id order).

    Examples:
        >>> [i.tolist() for i in episode_indices([1, 0, 1, 0], [1, 1, 0, 0])]
        [[3, 1], [2, 0]]
    """
    episode, step = as_numpy(episode), as_numpy(step)
    _check_frames(None, episode=episode, step=step)
    order = np.lexsort((step, episode))
    ep_sorted = episode[order]
    cuts = np.flatnonzero(np.diff(ep_sorted)) + 1
    return np.split(order, cuts)


def normalized_progress(episode, step) -> np.ndarray:
    """Within-episode progress in [0, 1] per frame: ``rank / (length - 1)`` (0 for 1-frame episodes).

    Examples:
        >>> normalized_progress([0, 0, 0, 1, 1], [0, 1, 2, 5, 6]).tolist()
        [0.0, 0.5, 1.0, 0.0, 1.0]
    """
    episode = as_numpy(episode)
    out = np.zeros(episode.shape[0], dtype=np.float64)
    for idx in episode_indices(episode, step):
        if len(idx) > 1:
            out[idx] = np.arange(len(idx)) / (len(idx) - 1)
    return out


def window_decomposition(z, episode, step, *, window: int = 4, frame_skip: int = 1):
    """Split every frame into window mean and centred residual, ``z_t = zbar_t + r_t``.

    Within each episode (ordered by step), frames ``s, s+k, ..., s+(W-1)k`` (k = ``frame_skip``)
    form non-overlapping windows; ``frame_skip=1`` gives windows of W consecutive frames. Frames in
    an incomplete trailing window are dropped.

    Returns:
        ``(zbar, r, rows)``: ``zbar`` and ``r`` [M, D] for the M kept frames, ``rows`` [M] their row
        indices in ``z``; rows of one window are contiguous (window-major).
    """
    z = as_numpy(z, np.float64)
    if window < 2:
        raise ValueError(f"{window=} must be >= 2 (W = 1 makes the residual identically zero)")
    if frame_skip < 1:
        raise ValueError(f"{frame_skip=} must be >= 1")
    _check_frames(z, episode=as_numpy(episode), step=as_numpy(step))
    rows = []
    for idx in episode_indices(episode, step):
        for phase in range(frame_skip):
            sub = idx[phase::frame_skip]
            n_win = len(sub) // window
            rows.append(sub[: n_win * window])
    rows = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
    if rows.size == 0:
        raise ValueError(
            f"no episode has {window} frames at frame_skip={frame_skip}; "
            "pass longer episodes or a smaller window"
        )
    zw = z[rows].reshape(-1, window, z.shape[1])  # [n_windows, W, D]
    zbar = np.broadcast_to(zw.mean(axis=1, keepdims=True), zw.shape)
    r = zw - zbar
    d = z.shape[1]
    return zbar.reshape(-1, d), r.reshape(-1, d), rows


@dataclass
class VarianceAllocation:
    """Per-dimension-averaged variances of the temporal decomposition (paper Figs. 2(c), 3(a)).

    Attributes:
        var_mean: var(zbar), the persistent component.
        var_residual: var(r), the centred residual.
        var_total: var(z) over the same frames (= var_mean + var_residual).
        n_windows: windows used.
    """

    var_mean: float
    var_residual: float
    var_total: float
    n_windows: int

    @property
    def residual_share(self) -> float:
        """var(r) / var(z): the residual's share of the total variance (paper Fig. 3(a))."""
        return self.var_residual / self.var_total if self.var_total > 0 else 0.0

    def to_mc_coordinates(self, window: int = 4) -> tuple[float, float]:
        """Map onto the Monte Carlo axes (appendix eq. "variance conversion"):
        ``v_eps = W/(W-1) var(r)``, ``v_c = var(zbar) - var(r)/(W-1)``."""
        v_eps = window / (window - 1) * self.var_residual
        return self.var_mean - self.var_residual / (window - 1), v_eps


def variance_allocation(z, episode, step, *, window: int = 4, frame_skip: int = 1) -> VarianceAllocation:
    """Empirical variance allocation between window mean and centred residual.

    Variances (population, ddof = 0) are computed independently per latent dimension over all kept
    frames and averaged over dimensions, the per-dimension scale of SIGReg's unit-variance target.

    Args:
        z: latents [N, D]; episode, step: [N] (see module docstring).
        window: W, frames per window (4 = the training window).
        frame_skip: stride between the frames of a window (1 = consecutive frames).

    Examples:
        >>> rng = np.random.default_rng(0)
        >>> z = np.repeat(rng.normal(size=(50, 3)), 4, axis=0)  # constant within windows of 4
        >>> va = variance_allocation(z, np.zeros(200, int), np.arange(200))
        >>> round(va.var_residual, 12), va.var_mean > 0.5
        (0.0, True)
    """
    zbar, r, rows = window_decomposition(z, episode, step, window=window, frame_skip=frame_skip)
    zk = as_numpy(z, np.float64)[rows]
    return VarianceAllocation(
        var_mean=float(zbar.var(axis=0).mean()),
        var_residual=float(r.var(axis=0).mean()),
        var_total=float(zk.var(axis=0).mean()),
        n_windows=len(rows) // window,
    )
