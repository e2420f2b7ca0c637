"""Distributional statistics of a frozen latent: its EP loss and its radial (norm) structure
(paper appendix "Additional Latent-Space Analysis", Table "EP loss of the full latent" and the
latent-norm histograms)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tclewm_rl.analysis.variance import as_numpy
from tclewm_rl.losses.sigreg import ep_null_mean, epps_pulley

__all__ = ["LatentEP", "latent_ep", "latent_norms"]


@dataclass
class LatentEP:
    """EP of a latent set along random directions.

    Attributes:
        loss: mean over directions of ``EP / N`` = ``sum_k w_k |phi_hat(t_k) - phi(t_k)|^2``, the
            weighted squared distance of the empirical characteristic function from N(0, 1)'s. It does
            not grow with N, so it compares latent sets of different sizes; the paper's table reports
            it in units of 1e-2 (``loss * 100``).
        statistic: mean over directions of the EP statistic itself (with the factor N, as SIGReg).
        null_loss: expected ``loss`` for exactly N(0, I) samples of this size,
            ``ep_null_mean() / N`` (the finite-sample floor).
        n_samples, num_proj: N samples per EP evaluation (the batch size) and the number of directions.
        per_direction: [num_proj] ``EP / N`` per direction.
    """

    loss: float
    statistic: float
    null_loss: float
    n_samples: int
    num_proj: int
    per_direction: np.ndarray


def latent_ep(
    z,
    *,
    num_proj: int = 1024,
    max_samples: int | None = None,
    batch_size: int | None = None,
    seed: int = 0,
    proj_chunk: int | None = None,
    knots: int = 17,
    t_max: float = 3.0,
) -> LatentEP:
    """EP loss of the full latent ``z`` along ``num_proj`` random unit directions.

    The directions are Gaussian, L2-normalised (as SIGReg draws them) and fixed by ``seed``. By
    default EP is evaluated on all frames at once (or a seeded subsample of ``max_samples``), i.e.
    on the latent's population marginal. With ``batch_size = B`` the (shuffled) frames are cut into
    batches of B, EP is evaluated per batch as SIGReg does in training, and averaged; ``loss`` then
    has the finite-sample floor ``ep_null_mean() / B`` (e.g. 0.41e-2 at B = 256, 0.82e-2 at
    B = 128), so values are comparable only at equal B. Fix B in advance (the representation report
    uses the checkpoint's training batch size, SIGReg's N in training), never by matching a
    reference value.

    Args:
        z: latents [N, D] (any N >= 2, D >= 1).
        num_proj: J, random directions.
        max_samples: subsample this many frames (None: all).
        batch_size: evaluate per batch of this many frames and average (None: one batch of all;
            an incomplete last batch is dropped).
        seed: seed of directions and subsample.
        proj_chunk: directions per ``epps_pulley`` call (None: about 2e7 / (N * knots), which keeps
            each call's N * chunk * knots intermediates near 80 MB).

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> res = latent_ep(torch.randn(4096, 16, generator=g), num_proj=64)
        >>> bool(abs(res.statistic - ep_null_mean()) < 0.3)
        True
    """
    x = torch.as_tensor(as_numpy(z, np.float32))
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"latent_ep expects z of shape [N >= 2, D]; got {tuple(x.shape)}")
    if num_proj < 1:
        raise ValueError(f"{num_proj=} must be >= 1")
    g = torch.Generator().manual_seed(seed)
    if max_samples is not None and x.shape[0] > max_samples:
        x = x[torch.randperm(x.shape[0], generator=g)[:max_samples]]
    if batch_size is not None:
        if not 2 <= batch_size <= x.shape[0]:
            raise ValueError(f"{batch_size=} must be in [2, N={x.shape[0]}]")
        n_b = x.shape[0] // batch_size
        x = x[torch.randperm(x.shape[0], generator=g)[: n_b * batch_size]].reshape(n_b, batch_size, -1)
    else:
        x = x[None]  # [1, N, D]
    n, d = x.shape[-2:]
    dirs = torch.randn(d, num_proj, generator=g)
    dirs = dirs / dirs.norm(dim=0, keepdim=True)  # [D, J]
    chunk = proj_chunk or max(1, int(2e7 // (x.shape[0] * n * knots)))
    stats = torch.cat(
        [
            epps_pulley(x @ dirs[:, s : s + chunk], knots=knots, t_max=t_max)
            for s in range(0, num_proj, chunk)
        ],
        dim=-1,
    ).mean(0)  # [n_batches, J] -> [J]
    per_dir = (stats / n).double().numpy()
    return LatentEP(
        loss=float(per_dir.mean()),
        statistic=float(stats.double().mean()),
        null_loss=ep_null_mean(knots, t_max) / n,
        n_samples=n,
        num_proj=num_proj,
        per_direction=per_dir,
    )


def latent_norms(z) -> tuple[np.ndarray, np.ndarray]:
    """Dimension-normalised ``||z_t|| / sqrt(D)`` and mean-normalised ``||z_t|| / mean ||z||`` per frame.

    Examples:
        >>> a, b = latent_norms(np.array([[3.0, 4.0], [0.0, 10.0]]))
        >>> np.round(a, 3).tolist(), np.round(b, 3).tolist()
        ([3.536, 7.071], [0.667, 1.333])
    """
    z = as_numpy(z, np.float64)
    if z.ndim != 2:
        raise ValueError(f"latents must be [N, D]; got shape {z.shape}")
    norm = np.linalg.norm(z, axis=1)
    return norm / np.sqrt(z.shape[1]), norm / norm.mean()
