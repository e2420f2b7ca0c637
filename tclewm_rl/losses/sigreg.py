"""Sketched Isotropic Gaussian Regularisation (SIGReg) and its building blocks.

The Epps-Pulley (EP) statistic measures how far 1-D samples are from N(0, 1) through their
empirical characteristic function; SIGReg averages it over random unit directions in latent space
(LeJEPA, arXiv:2511.08544; LeWorldModel; TC-LeWM applies it to the temporally centred residual).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["epps_pulley", "ep_knots_and_weights", "ep_null_mean", "temporal_residual"]


def ep_knots_and_weights(
    knots: int = 17, t_max: float = 3.0, *, device=None, dtype=torch.float32
) -> tuple[Tensor, Tensor]:
    """Knots ``t_k`` evenly spaced on ``[0, t_max]`` and the EP quadrature weights ``w_k``.

    ``w_k`` = trapezoid weights on ``[0, t_max]``, doubled (the integrand is even in ``t``), times
    the Gaussian window ``exp(-t_k^2 / 2)``.

    Examples:
        >>> t, w = ep_knots_and_weights()
        >>> t.shape, w.shape
        (torch.Size([17]), torch.Size([17]))
        >>> float(t[-1])
        3.0
    """
    if knots < 2:
        raise ValueError(f"{knots=} must be >= 2 for a trapezoid rule")
    if not t_max > 0:
        raise ValueError(f"{t_max=} must be > 0")
    t = torch.linspace(0.0, t_max, knots, device=device, dtype=dtype)
    dt = t_max / (knots - 1)
    trap = torch.full((knots,), dt, device=device, dtype=dtype)
    trap[0] = trap[-1] = dt / 2
    w = 2.0 * trap * torch.exp(-0.5 * t**2)
    return t, w


def epps_pulley(x: Tensor, *, knots: int = 17, t_max: float = 3.0) -> Tensor:
    """Epps-Pulley normality statistic of 1-D samples against N(0, 1).

    ``EP = N * sum_k w_k |phi_hat(t_k) - exp(-t_k^2/2)|^2`` with ``phi_hat(t) = mean_n exp(i t x_n)``.

    Args:
        x: samples, shape ``[..., N, J]``: N samples along dim -2, J independent 1-D problems
            (e.g. projections) along dim -1.
        knots: number of quadrature knots on ``[0, t_max]``.
        t_max: upper end of the integration range.

    Returns:
        The statistic per problem, shape ``[..., J]``. Near its null value (about 1.05 for the default
        knots, see :func:`ep_null_mean`) for standard normal samples, large for collapsed or shifted ones.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> ep_gauss = epps_pulley(torch.randn(512, 64, generator=g)).mean()
        >>> ep_const = epps_pulley(torch.zeros(512, 64)).mean()
        >>> bool(ep_gauss < 2.0 < ep_const)
        True
    """
    if x.dim() < 2:
        raise ValueError(f"epps_pulley expects x of shape [..., N, J]; got {tuple(x.shape)}")
    n = x.shape[-2]
    if n < 2:
        raise ValueError(f"epps_pulley needs N >= 2 samples along dim -2; got shape {tuple(x.shape)}")
    t, w = ep_knots_and_weights(knots, t_max, device=x.device, dtype=torch.float32)
    xf = x.float()
    tx = xf.unsqueeze(-1) * t  # [..., N, J, K]
    cos_mean = tx.cos().mean(dim=-3)  # [..., J, K]
    sin_mean = tx.sin().mean(dim=-3)
    target = torch.exp(-0.5 * t**2)
    err = (cos_mean - target) ** 2 + sin_mean**2  # |phi_hat - phi|^2, phi real
    return n * (err * w).sum(dim=-1)


def temporal_residual(z: Tensor, window: int) -> Tensor:
    """Temporally centred residual ``r_t = z_t - mean(z over its window)``.

    The time axis (dim -2, length T) is cut into consecutive, non-overlapping windows of
    ``window`` frames; each frame is centred on the mean of its own window. ``window = T`` centres
    on the whole clip (the TC-LeWM default, W = T = 4).

    Args:
        z: latents ``[..., T, D]``.
        window: W >= 2 and dividing T.

    Returns:
        ``r`` with the shape of ``z``; the mean of ``r`` over every window is zero.

    Examples:
        >>> z = torch.arange(8.0).reshape(4, 2)  # T = 4, D = 2
        >>> temporal_residual(z, 4)[:, 0]
        tensor([-3., -1.,  1.,  3.])
    """
    if z.dim() < 2:
        raise ValueError(f"temporal_residual expects z of shape [..., T, D]; got {tuple(z.shape)}")
    if window < 2:
        raise ValueError(
            f"{window=} must be >= 2: with W = 1 the residual z_t - mean(z_t) is identically 0 "
            "and SIGReg on it has no meaning. Use target='latent' for Raw LeWM instead."
        )
    t = z.shape[-2]
    if window > t:
        raise ValueError(f"{window=} is longer than the T = {t} frames of the clip; choose W <= T")
    if t % window:
        raise ValueError(f"{window=} must divide the clip length T = {t} (non-overlapping windows)")
    *lead, _, d = z.shape
    zw = z.reshape(*lead, t // window, window, d)
    return (zw - zw.mean(dim=-2, keepdim=True)).reshape(z.shape)


# Null expectation of the EP statistic under exact N(0,1) samples: E|phi_hat - phi|^2 =
# (1 - exp(-t^2)) / N, so E[EP] = sum_k w_k (1 - exp(-t_k^2)). Kept as a helper for analysis/tests.
def ep_null_mean(knots: int = 17, t_max: float = 3.0) -> float:
    """Expected EP statistic for i.i.d. N(0, 1) samples (independent of N).

    Examples:
        >>> round(ep_null_mean(), 3)
        1.052
    """
    t, w = ep_knots_and_weights(knots, t_max, dtype=torch.float64)
    return float((w * (1 - torch.exp(-(t**2)))).sum())
