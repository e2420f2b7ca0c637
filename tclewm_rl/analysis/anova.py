"""Latent content attribution by sequential ANOVA (paper Fig. 3(b); appendix "Latent content
attribution").

PCA keeps the top 8 components of the frozen latents; each component's variance is split, with
type-I (sequential) sums of squares in the fixed order

    task identity -> within-episode progress stage (10 bins) -> trajectory identity -> unexplained,

and the per-component shares are averaged with the explained-variance ratios as weights.

How each factor is modelled (all categorical, cumulative least-squares fits):

- **task**: one mean per task;
- **progress**: one mean per (task, stage) cell. A frame's stage is
  ``min(floor(p * n_stages), n_stages - 1)`` with ``p = rank / (length - 1)`` its position in its
  own episode (:func:`progress_stage`), i.e. progress is *normalised time within the episode*, not
  a task-phase label (grasped, lifted, ...). The profile over stages may differ between tasks (a
  profile shared by all tasks is a special case); the progress share is what the cells add over
  the task means;
- **trajectory**: the cells plus one offset per episode, so trajectory only gets the between-episode
  variation left after task and progress, as the paper intends;
- **unexplained**: ``1 -`` the three shares above, the variance of the component that no task,
  cell or episode mean captures: variation within a stage bin, and each episode's own departure
  from its task's stage profile beyond a constant offset. It is *not* the within-window residual
  ``r = z - z̄`` of TC-LeWM or of the variance allocation, which is a different decomposition.

Episodes and cells are nested in tasks, so the least-squares fits are solved task by task.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tclewm_rl.analysis.variance import _check_frames, as_numpy, normalized_progress

__all__ = ["FACTORS", "progress_stage", "sequential_anova", "ContentAttribution", "content_attribution"]

# "unexplained" was "residual" before 2026-12-15 (report.json keys ``attribution/residual`` and
# ``content_attribution.shares.residual``); renamed so it is not confused with r = z - z̄.
FACTORS = ("task", "progress", "trajectory", "unexplained")


def progress_stage(episode, step, n_stages: int = 10) -> np.ndarray:
    """Ordered progress stage per frame, ``min(floor(progress * n_stages), n_stages - 1)``.

    ``progress = rank / (length - 1)`` is the frame's position in its own episode (frames ordered
    by ``step``), so every episode spans all stages whatever its length.

    Examples:
        >>> progress_stage(np.zeros(5, int), np.arange(5), n_stages=2).tolist()
        [0, 0, 1, 1, 1]
    """
    if n_stages < 1:
        raise ValueError(f"{n_stages=} must be >= 1")
    p = normalized_progress(episode, step)
    return np.minimum((p * n_stages).astype(np.int64), n_stages - 1)


def _codes(x: np.ndarray) -> np.ndarray:
    return np.unique(x, return_inverse=True)[1].reshape(-1)


def sequential_anova(y, task, stage, episode) -> np.ndarray:
    """Type-I variance shares of ``y`` for task -> (task, stage) -> episode.

    Args:
        y: responses [N] or [N, C] (C columns analysed independently).
        task, stage, episode: [N] integer factor levels per row.

    Returns:
        shares [C, 4] in the order of :data:`FACTORS` (task, progress, trajectory, unexplained); each
        row sums to 1 (rows of a constant column are all 0).

    Examples:
        >>> task = np.repeat([0, 1], 4); ep = np.repeat([0, 1, 2, 3], 2); stage = np.tile([0, 1], 4)
        >>> y = 4.0 * task + np.array([0, 0, 1, 1, 0, 0, -1, -1])  # task + episode offsets
        >>> np.round(sequential_anova(y, task, stage, ep), 3).tolist()
        [[0.9, 0.0, 0.1, 0.0]]
    """
    y = as_numpy(y, np.float64)
    y = y[:, None] if y.ndim == 1 else y
    task, stage, episode = as_numpy(task), as_numpy(stage), as_numpy(episode)
    _check_frames(y, task=task, stage=stage, episode=episode)
    yc = y - y.mean(axis=0)
    ss_tot = (yc**2).sum(axis=0)
    ss = np.zeros((3, y.shape[1]))
    for t in np.unique(task):
        sel = task == t
        yt = yc[sel]
        ss[0] += sel.sum() * yt.mean(axis=0) ** 2  # projection on the task mean
        cell, ep = _codes(stage[sel]), _codes(episode[sel])
        n_cell, n_ep = cell.max() + 1, ep.max() + 1
        x_cell = np.zeros((len(yt), n_cell))
        x_cell[np.arange(len(yt)), cell] = 1.0
        counts = x_cell.sum(axis=0)
        ss[1] += ((x_cell.T @ yt) ** 2 / counts[:, None]).sum(axis=0)  # cell means
        x_ep = np.zeros((len(yt), n_ep))
        x_ep[np.arange(len(yt)), ep] = 1.0
        design = np.hstack([x_cell, x_ep])  # rank-deficient (both contain the task mean): lstsq copes
        coef, *_ = np.linalg.lstsq(design, yt, rcond=None)
        ss[2] += ((design @ coef) ** 2).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        cum = np.where(ss_tot > 0, ss / ss_tot, 0.0)  # cumulative R^2 after each factor
    shares = np.stack(
        [cum[0], cum[1] - cum[0], cum[2] - cum[1], np.where(ss_tot > 0, 1 - cum[2], 0.0)], axis=1
    )
    return np.clip(shares, 0.0, 1.0)


@dataclass
class ContentAttribution:
    """Result of :func:`content_attribution`.

    Attributes:
        shares: factor -> variance share, weighted over components by explained-variance ratio
            (normalised by the ratios' sum, so the four shares add up to 1).
        per_component: [n_components, 4] shares of each principal component (order of FACTORS).
        explained_variance_ratio: [n_components] PCA explained-variance ratios.
    """

    shares: dict[str, float]
    per_component: np.ndarray
    explained_variance_ratio: np.ndarray


def content_attribution(
    z, task, episode, step, *, n_components: int = 8, n_stages: int = 10, seed: int = 0
) -> ContentAttribution:
    """How latent variation divides into task, progress stage, trajectory identity and the rest.

    ``shares`` has the keys of :data:`FACTORS`; ``"unexplained"`` is what task, (task, stage)
    cells and episodes leave (see the module docstring for how each factor is modelled).

    Args:
        z: latents [N, D]; task, episode, step: [N] (see :mod:`tclewm_rl.analysis.variance`).
        n_components: principal components kept (8 in the paper; capped at D).
        n_stages: progress bins (10 in the paper).
        seed: PCA solver seed (only matters for the randomized solver on large inputs).

    Examples:
        >>> rng = np.random.default_rng(0)
        >>> task, ep = np.repeat(np.arange(4), 40), np.repeat(np.arange(16), 10)
        >>> step = np.tile(np.arange(10), 16)
        >>> z = np.stack([3.0 * task, rng.normal(size=160)], 1)
        >>> res = content_attribution(z, task, ep, step)
        >>> res.shares["task"] > 0.9
        True
    """
    from sklearn.decomposition import PCA

    z = as_numpy(z, np.float64)
    task, episode, step = as_numpy(task), as_numpy(episode), as_numpy(step)
    _check_frames(z, task=task, episode=episode, step=step)
    k = min(n_components, z.shape[1], z.shape[0])
    pca = PCA(n_components=k, random_state=seed)
    pcs = pca.fit_transform(z)  # [N, k]
    stage = progress_stage(episode, step, n_stages)
    per_comp = sequential_anova(pcs, task, stage, episode)  # [k, 4]
    evr = pca.explained_variance_ratio_
    weighted = (evr[:, None] * per_comp).sum(axis=0) / evr.sum()
    return ContentAttribution(
        shares=dict(zip(FACTORS, map(float, weighted))),
        per_component=per_comp,
        explained_variance_ratio=evr,
    )
