"""Sketched Isotropic Gaussian Regularisation (SIGReg) and its building blocks.

The Epps-Pulley (EP) statistic measures how far 1-D samples are from N(0, 1) through their
empirical characteristic function; SIGReg averages it over random unit directions in latent space
(LeJEPA, arXiv:2511.08544; LeWorldModel, arXiv:2603.19312; TC-LeWM applies it to the temporally
centred residual ``r_t = z_t - mean(z over its window)``).

Implementation notes (why the code looks the way it does):

- The knots are evenly spaced, ``t_k = k * dt``, so ``exp(i t_k x) = exp(i dt x) ** k``. The
  characteristic-function sums are computed by repeated complex multiplication from a single
  ``cos``/``sin`` evaluation, and the backward pass evaluates ``sum_k a_k exp(i dt x) ** k`` by
  Horner's rule. Neither pass materialises the ``[N, J, K]`` tensor of the direct formula
  (``x.unsqueeze(-1) * t`` followed by ``cos``/``sin``): memory is O(N * J) instead of
  O(N * J * K), and on CPU the work is done in row chunks that stay in cache. See
  ``benchmarks/sigreg.py`` for the measured speed-up against the direct formula.
- Everything runs in float32 (float64 if the input is float64) with autocast disabled, so bf16
  encoders get a float32 statistic.
- Under ``torch.distributed`` the per-rank sums and sample counts are summed over ranks with an
  autograd-aware all-reduce (:mod:`tclewm_rl.losses.distributed`), so the value and its gradient
  equal those of a single process on the concatenated batch.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives.common import LossModule

from tclewm_rl import keys
from tclewm_rl.losses.distributed import all_reduce_sum, broadcast_ints, is_distributed

__all__ = [
    "epps_pulley",
    "ep_knots_and_weights",
    "ep_null_mean",
    "temporal_residual",
    "window_mean",
    "sample_directions",
    "sigreg_statistic",
    "SIGRegConfig",
    "SIGRegLoss",
]

logger = logging.getLogger(__name__)

Centering = Literal["block", "sliding"]

# Row-chunk size of the CPU kernel, in elements per intra-op thread: 2^15 complex64 values are
# 256 KiB, so the few live arrays of one chunk stay in L2 across the K knot iterations. (Measured
# on this project's 2-core Xeon: 256 rows x N=128 was 8-9x faster than the direct formula, one big
# chunk only ~5x.) Accelerators take one chunk: there launch count, not cache, is what matters.
_CPU_CHUNK_ELEMS = 1 << 15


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


# --------------------------------------------------------------------------------------------
# Kernel: characteristic-function sums over the samples of each row.
# --------------------------------------------------------------------------------------------


def _chunk_rows(rows: Tensor) -> int:
    r, n = rows.shape
    if rows.device.type != "cpu":
        return r
    return max(1, min(r, (_CPU_CHUNK_ELEMS * max(1, torch.get_num_threads())) // max(n, 1)))


class _CFSums(torch.autograd.Function):
    """``x [R, N] -> s [R, K-1, 2]``: ``s[r, k-1] = (sum_n cos(k dt x_rn), sum_n sin(k dt x_rn))``.

    Knot ``k = 0`` is left out (its sums are ``(N, 0)`` and carry no gradient).
    """

    @staticmethod
    def forward(ctx, x: Tensor, dt: float, nk: int, chunk: int) -> Tensor:
        y = x * dt
        e = torch.complex(torch.cos(y), torch.sin(y))  # exp(i dt x), [R, N] complex
        r = x.shape[0]
        out = torch.empty(r, nk, dtype=e.dtype, device=x.device)  # [R, K-1] complex sums
        for r0 in range(0, r, chunk):
            ec = e[r0 : r0 + chunk]
            zk = ec
            out[r0 : r0 + chunk, 0] = ec.sum(-1)
            for k in range(1, nk):
                zk = zk * ec  # exp(i (k+1) dt x)
                out[r0 : r0 + chunk, k] = zk.sum(-1)
        ctx.save_for_backward(e)
        ctx.dt, ctx.nk, ctx.chunk = dt, nk, chunk
        return torch.view_as_real(out)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor):
        # d/dx sum_k [gc_k cos(t_k x) + gs_k sin(t_k x)] = Re( sum_k t_k (gs_k + i gc_k) e^k ),
        # e = exp(i dt x): a polynomial in e, evaluated by Horner's rule (no K-fold tensor).
        (e,) = ctx.saved_tensors
        dt, nk, chunk = ctx.dt, ctx.nk, ctx.chunk
        tk = torch.arange(1, nk + 1, device=e.device, dtype=grad.dtype) * dt
        a = torch.complex(grad[..., 1], grad[..., 0]) * tk  # [R, K-1]
        a = a.T.contiguous().unsqueeze(-1)  # [K-1, R, 1]
        gx = torch.empty(e.shape, dtype=grad.dtype, device=e.device)
        for r0 in range(0, e.shape[0], chunk):
            ec = e[r0 : r0 + chunk]
            ac = a[:, r0 : r0 + chunk]
            p = ac[nk - 1] * ec  # in place from here on: ~20 % faster than addcmul on CPU
            for k in range(nk - 2, -1, -1):
                p.add_(ac[k]).mul_(ec)
            gx[r0 : r0 + chunk] = p.real
        return gx, None, None, None


def _cf_sums(rows: Tensor, knots: int, t_max: float) -> Tensor:
    """Characteristic-function sums of each row of ``rows [R, N]`` at knots 1..K-1: ``[R, K-1, 2]``."""
    rows = rows.contiguous()
    return _CFSums.apply(rows, t_max / (knots - 1), knots - 1, _chunk_rows(rows))


def _ep_from_sums(sums: Tensor, n: Tensor | float, knots: int, t_max: float) -> Tensor:
    """EP statistic ``[...]`` from the sums ``[..., K-1, 2]`` of ``n`` samples."""
    t, w = ep_knots_and_weights(knots, t_max, device=sums.device, dtype=sums.dtype)
    mean = sums / n
    err = (mean[..., 0] - torch.exp(-0.5 * t[1:] ** 2)) ** 2 + mean[..., 1] ** 2  # |phi_hat - phi|^2
    return n * (err * w[1:]).sum(-1)


def _compute_dtype(x: Tensor) -> torch.dtype:
    return torch.float64 if x.dtype == torch.float64 else torch.float32


def epps_pulley(x: Tensor, *, knots: int = 17, t_max: float = 3.0) -> Tensor:
    """Epps-Pulley normality statistic of 1-D samples against N(0, 1).

    ``EP = N * sum_k w_k |phi_hat(t_k) - exp(-t_k^2/2)|^2`` with ``phi_hat(t) = mean_n exp(i t x_n)``
    (Epps & Pulley 1983; the SIGReg form of LeJEPA, arXiv:2511.08544).

    Args:
        x: samples, shape ``[..., N, J]``: N samples along dim -2, J independent 1-D problems
            (e.g. projections) along dim -1. Any float dtype; computed in float32 (float64 for
            float64 input).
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
    ep_knots_and_weights(knots, t_max)  # validates knots / t_max with a clear message
    with torch.autocast(device_type=x.device.type, enabled=False):
        xf = x.to(_compute_dtype(x))
        rows = xf.movedim(-2, -1).reshape(-1, n)  # [... * J, N]
        sums = _cf_sums(rows, knots, t_max)  # [... * J, K-1, 2]
        return _ep_from_sums(sums, n, knots, t_max).reshape(*x.shape[:-2], x.shape[-1])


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


# --------------------------------------------------------------------------------------------
# Temporal decomposition z = z_bar + r.
# --------------------------------------------------------------------------------------------


def _check_window(window: int, t: int, centering: str) -> None:
    if centering not in ("block", "sliding"):
        raise ValueError(f"{centering=} must be 'block' (non-overlapping windows) or 'sliding'")
    if window < 2:
        raise ValueError(
            f"{window=} must be >= 2: with W = 1 the residual z_t - mean(z_t) is identically 0 "
            "and SIGReg on it has no meaning. Use target='latent' for Raw LeWM instead."
        )
    if window > t:
        raise ValueError(
            f"{window=} is longer than the T = {t} frames of the clip; choose W <= T "
            "(or sample longer windows)"
        )
    if centering == "block" and t % window:
        raise ValueError(
            f"{window=} must divide the clip length T = {t} for centering='block' "
            "(non-overlapping windows); choose a divisor of T or centering='sliding'"
        )


def _sliding_matrix(t: int, window: int, device, dtype) -> Tensor:
    """``M [T, T]``, row ``s`` averaging frames ``s - (W-1)//2 .. s + W//2`` clipped to the clip."""
    idx = torch.arange(t, device=device)
    lo = (idx - (window - 1) // 2).clamp(min=0)
    hi = (idx + window // 2).clamp(max=t - 1)
    m = ((idx[None, :] >= lo[:, None]) & (idx[None, :] <= hi[:, None])).to(dtype)
    return m / m.sum(-1, keepdim=True)


def window_mean(z: Tensor, window: int, *, centering: Centering = "block") -> Tensor:
    """Temporally persistent component ``z_bar_t``: the mean of ``z`` over the window of frame t.

    Args:
        z: latents ``[..., T, D]``.
        window: W >= 2 frames (W <= T; for ``"block"`` W must divide T).
        centering: ``"block"`` cuts the clip into consecutive non-overlapping windows of W frames
            (the paper's setting; W = T = 4 centres on the whole training clip). ``"sliding"``
            centres each frame s on frames ``s - (W-1)//2 .. s + W//2``, clipped at the clip's ends
            (so edge frames average fewer frames).

    Returns:
        ``z_bar`` with the shape of ``z``.

    Examples:
        >>> z = torch.arange(4.0).reshape(4, 1)  # T = 4, D = 1
        >>> window_mean(z, 2)[:, 0]
        tensor([0.5000, 0.5000, 2.5000, 2.5000])
        >>> window_mean(z, 3, centering="sliding")[:, 0]
        tensor([0.5000, 1.0000, 2.0000, 2.5000])
    """
    if z.dim() < 2:
        raise ValueError(f"window_mean expects z of shape [..., T, D]; got {tuple(z.shape)}")
    *lead, t, d = z.shape
    _check_window(window, t, centering)
    if centering == "block":
        zw = z.reshape(*lead, t // window, window, d)
        return zw.mean(dim=-2, keepdim=True).expand_as(zw).reshape(z.shape)
    m = _sliding_matrix(t, window, z.device, z.dtype)
    return torch.einsum("st,...td->...sd", m, z)


def temporal_residual(z: Tensor, window: int, *, centering: Centering = "block") -> Tensor:
    """Temporally centred residual ``r_t = z_t - mean(z over its window)``.

    The time axis (dim -2, length T) is cut into consecutive, non-overlapping windows of
    ``window`` frames; each frame is centred on the mean of its own window. ``window = T`` centres
    on the whole clip (the TC-LeWM default, W = T = 4). ``centering="sliding"`` uses a window
    centred on each frame instead (see :func:`window_mean`).

    Args:
        z: latents ``[..., T, D]``.
        window: W >= 2 and dividing T.
        centering: ``"block"`` (default) or ``"sliding"``.

    Returns:
        ``r`` with the shape of ``z``; the mean of ``r`` over every window is zero.

    Examples:
        >>> z = torch.arange(8.0).reshape(4, 2)  # T = 4, D = 2
        >>> temporal_residual(z, 4)[:, 0]
        tensor([-3., -1.,  1.,  3.])
    """
    if z.dim() < 2:
        raise ValueError(f"temporal_residual expects z of shape [..., T, D]; got {tuple(z.shape)}")
    *lead, t, d = z.shape
    _check_window(window, t, centering)
    if centering == "block":
        zw = z.reshape(*lead, t // window, window, d)
        return (zw - zw.mean(dim=-2, keepdim=True)).reshape(z.shape)
    return z - window_mean(z, window, centering=centering)


# --------------------------------------------------------------------------------------------
# Directions and the SIGReg value.
# --------------------------------------------------------------------------------------------

_MASK64 = (1 << 64) - 1


def _mix_seed(seed: int, step: int) -> int:
    """SplitMix64 of (seed, step): decorrelated generator seeds for consecutive steps."""
    x = (seed * 0x9E3779B97F4A7C15 + step + 0x632BE59BD9B4E019) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return (x ^ (x >> 31)) & ((1 << 63) - 1)


def sample_directions(
    dim: int, num_directions: int, *, seed: int, step: int, device=None, dtype=torch.float32
) -> Tensor:
    """``num_directions`` L2-normalised Gaussian directions ``[D, J]``, a pure function of (seed, step).

    Drawn on the CPU from a ``torch.Generator`` seeded with a hash of ``(seed, step)``, then moved to
    ``device``: the same ``(seed, step)`` gives the same directions on every rank, device and run.

    Examples:
        >>> a = sample_directions(8, 4, seed=0, step=3)
        >>> a.shape, bool(torch.allclose(a.norm(dim=0), torch.ones(4)))
        (torch.Size([8, 4]), True)
        >>> bool((a == sample_directions(8, 4, seed=0, step=3)).all())
        True
        >>> bool((a == sample_directions(8, 4, seed=0, step=4)).all())
        False
    """
    if dim < 1 or num_directions < 1:
        raise ValueError(f"need dim >= 1 and num_directions >= 1; got {dim=}, {num_directions=}")
    g = torch.Generator(device="cpu").manual_seed(_mix_seed(int(seed), int(step)))
    # Drawn as [J, D] and normalised along contiguous rows (10x faster than a column norm); the
    # returned [D, J] is its transpose, whose .mT is the contiguous [J, D] the projection wants.
    a = torch.randn(num_directions, dim, generator=g, dtype=torch.float32)
    a = a / a.norm(dim=1, keepdim=True)
    return a.to(device=device, dtype=dtype).T


def sigreg_statistic(
    x: Tensor,
    directions: Tensor,
    *,
    knots: int = 17,
    t_max: float = 3.0,
    all_reduce: bool = True,
    group=None,
) -> Tensor:
    """SIGReg value: the EP statistic of ``x @ directions`` over dim -2, averaged over the rest.

    Args:
        x: ``[..., N, D]``: N samples (along dim -2) for each leading index, e.g. ``[T, B, D]`` for
            "per time step over the batch".
        directions: ``[D, J]`` unit columns (see :func:`sample_directions`).
        knots, t_max: EP quadrature (17 knots on [0, 3] by default).
        all_reduce: when ``torch.distributed`` is initialised, sum the characteristic-function
            sums and the sample counts over the ranks of ``group`` (the value is then that of the
            concatenated global batch, N = sum of the ranks' N). Every rank must use the same
            ``directions``. Ignored in a single process.
        group: process group for the all-reduce (default: the world).

    Returns:
        A scalar in float32 (float64 for float64 input): mean over leading indices and directions.

    Examples:
        >>> x = torch.randn(4, 256, 16)  # [T, B, D]
        >>> a = sample_directions(16, 64, seed=0, step=0)
        >>> bool(sigreg_statistic(x, a) < 2.0 < sigreg_statistic(torch.zeros_like(x), a))
        True
    """
    if x.dim() < 2:
        raise ValueError(f"sigreg expects x of shape [..., N, D]; got {tuple(x.shape)}")
    *lead, n, d = x.shape
    if directions.dim() != 2 or directions.shape[0] != d:
        raise ValueError(
            f"directions must be [D, J] with D = {d} (the last dim of x); got {tuple(directions.shape)}"
        )
    ep_knots_and_weights(knots, t_max)  # validates knots / t_max
    dist_on = all_reduce and is_distributed(group)
    if n < 2 and not dist_on:
        raise ValueError(f"SIGReg needs N >= 2 samples along dim -2 of x; got shape {tuple(x.shape)}")
    with torch.autocast(device_type=x.device.type, enabled=False):
        dtype = _compute_dtype(x)
        xf = x.to(dtype)
        a = directions.to(device=x.device, dtype=dtype)
        proj = torch.matmul(a.mT, xf.mT)  # [..., J, N]
        sums = _cf_sums(proj.reshape(-1, n), knots, t_max)  # [... * J, K-1, 2]
        count: Tensor | float = float(n)
        if dist_on:
            flat = torch.cat([sums.reshape(-1), sums.new_full((1,), float(n))])
            flat = all_reduce_sum(flat, group)
            sums, count = flat[:-1].view_as(sums), flat[-1].detach()
        return _ep_from_sums(sums, count, knots, t_max).mean()


# --------------------------------------------------------------------------------------------
# The loss module.
# --------------------------------------------------------------------------------------------


@dataclass
class SIGRegConfig:
    """Configuration of :class:`SIGRegLoss`.

    Attributes:
        target: ``"latent"`` (Raw LeWM: SIGReg on z) or ``"residual"`` (TC-LeWM: SIGReg on
            ``r = z - z_bar``, z_bar the mean over the temporal window).
        window: W, frames per centering window (residual target only); >= 2, <= T.
        centering: ``"block"`` (non-overlapping windows, the paper) or ``"sliding"``.
        num_directions: J random directions per call.
        knots: EP quadrature knots on ``[0, t_max]``.
        t_max: EP integration range.
        seed: base seed of the direction generator; ``None`` draws one from torch's global RNG at
            construction (so ``torch.manual_seed`` makes runs reproducible).
        weight: multiplies the statistic in ``loss_sigreg``.
    """

    target: Literal["latent", "residual"] = "latent"
    window: int = 4
    centering: Centering = "block"
    num_directions: int = 1024
    knots: int = 17
    t_max: float = 3.0
    seed: int | None = None
    weight: float = 1.0

    def __post_init__(self):
        if self.target not in ("latent", "residual"):
            raise ValueError(f"target={self.target!r} must be 'latent' (Raw LeWM) or 'residual' (TC-LeWM)")
        if self.centering not in ("block", "sliding"):
            raise ValueError(f"centering={self.centering!r} must be 'block' or 'sliding'")
        if self.target == "residual" and self.window < 2:
            raise ValueError(
                f"window={self.window} must be >= 2: with W = 1 the residual z_t - mean(z_t) is "
                "identically 0 and SIGReg on it has no meaning. Use target='latent' for Raw LeWM."
            )
        if self.num_directions < 1:
            raise ValueError(f"num_directions={self.num_directions} must be >= 1 (LeWM uses 1024)")
        if self.knots < 2:
            raise ValueError(f"knots={self.knots} must be >= 2 (LeWM uses 17)")
        if not self.t_max > 0:
            raise ValueError(f"t_max={self.t_max} must be > 0 (LeWM uses 3.0)")
        if not self.weight >= 0:
            raise ValueError(f"weight={self.weight} must be >= 0")


class SIGRegLoss(LossModule):
    """SIGReg on the latent (Raw LeWM) or on its temporally centred residual (TC-LeWM).

    Reads latents ``z [*B, T, D]`` (all leading dims are samples, T frames, D features), projects
    them on J fresh L2-normalised random directions, computes the Epps-Pulley statistic per time
    step over the samples (N = prod(B), or the global batch under ``torch.distributed``) and
    averages over time steps and directions (LeJEPA arXiv:2511.08544, LeWorldModel
    arXiv:2603.19312). With ``target="residual"`` the statistic is computed on
    ``r_t = z_t - mean(z over the window of t)`` instead (TC-LeWM): invariant to anything constant
    within a window, and heavily penalising ``r = 0`` (collapse within a window).

    Direction seeding rule: call number ``s`` (a counter, incremented at every forward and saved in
    ``state_dict``) draws its directions from a CPU generator seeded with ``hash(seed, s)``
    (:func:`sample_directions`). Directions are thus fresh at every call, reproducible, and the
    same on every rank as long as the ranks agree on ``(seed, s)``: at the first call under
    ``torch.distributed`` the loss adopts rank 0's ``(seed, s)``, and the ranks must then call it
    equally often (as a DDP training loop does). :meth:`set_step` aligns the counter with an
    external step (e.g. the optimizer step after a resume).

    Window checks: ``window < 2`` is refused at construction (``r`` would be identically 0);
    ``window > T`` and, for ``centering="block"``, a window that does not divide T are refused at
    the first forward, which is where T is known. The statistic is float32 even for bf16 latents.

    Args:
        target: ``"latent"`` or ``"residual"``.

    Keyword Args:
        window, centering, num_directions, knots, t_max, seed, weight: see :class:`SIGRegConfig`.
        group: process group for the distributed all-reduce (default: the world).

    Outputs (a TensorDict with empty batch size): ``loss_sigreg`` (``weight`` x statistic, with
    gradient) and ``sigreg`` (the statistic, detached).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> loss = SIGRegLoss("residual", window=4, num_directions=256, seed=0)
        >>> z = torch.randn(64, 4, 32, requires_grad=True)  # [B, T, D]
        >>> out = loss(TensorDict({"latent": z}, batch_size=[64, 4]))
        >>> sorted(out.keys())
        ['loss_sigreg', 'sigreg']
        >>> out["loss_sigreg"].backward()
        >>> z.grad.shape
        torch.Size([64, 4, 32])
        >>> loss_sigreg, stat = loss(latent=torch.randn(64, 4, 32))  # tensors in, tensors out
        >>> SIGRegLoss("residual", window=1)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
            ...
        ValueError: window=1 must be >= 2: with W = 1 the residual z_t - mean(z_t) is identically 0 ...
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            latent (NestedKey): the latents ``[*B, T, D]``. Defaults to ``"latent"``.
        """

        latent: NestedKey = keys.LATENT

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_sigreg", "sigreg"]

    def __init__(
        self,
        target: Literal["latent", "residual"] = "latent",
        *,
        window: int = 4,
        centering: Centering = "block",
        num_directions: int = 1024,
        knots: int = 17,
        t_max: float = 3.0,
        seed: int | None = None,
        weight: float = 1.0,
        group=None,
    ) -> None:
        super().__init__()
        self.config = SIGRegConfig(
            target=target,
            window=window,
            centering=centering,
            num_directions=num_directions,
            knots=knots,
            t_max=t_max,
            seed=seed,
            weight=weight,
        )
        self.group = group
        self._seed = int(seed) if seed is not None else int(torch.randint(0, 2**62, ()).item())
        self._step = 0
        self._synced = False

    @classmethod
    def from_config(cls, cfg: SIGRegConfig, *, group=None) -> SIGRegLoss:
        """Build the loss from a :class:`SIGRegConfig`."""
        return cls(**{**cfg.__dict__}, group=group)

    # -- keys ------------------------------------------------------------------------------
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        return [self.tensor_keys.latent]

    @in_keys.setter
    def in_keys(self, values):  # LossModule's base __init__ may assign it; keys come from tensor_keys
        pass

    # -- direction stream ------------------------------------------------------------------
    @property
    def seed(self) -> int:
        return self._seed

    @property
    def step(self) -> int:
        """Number of direction draws so far (the index of the next draw)."""
        return self._step

    def set_step(self, step: int) -> None:
        """Set the direction counter, e.g. to the optimizer step, so directions follow the step."""
        self._step = int(step)

    def get_extra_state(self):
        return {"seed": self._seed, "step": self._step}

    def set_extra_state(self, state) -> None:
        self._seed, self._step = int(state["seed"]), int(state["step"])
        self._synced = False

    def draw_directions(self, dim: int, device=None) -> Tensor:
        """The next ``[D, J]`` directions of the stream; advances the counter by one."""
        if not self._synced and is_distributed(self.group):
            seed, step = broadcast_ints([self._seed, self._step], group=self.group)
            if (seed, step) != (self._seed, self._step):
                logger.info("SIGReg directions: adopted rank 0's (seed, step) = (%d, %d)", seed, step)
            self._seed, self._step = seed, step
            self._synced = True
        a = sample_directions(
            dim, self.config.num_directions, seed=self._seed, step=self._step, device=device
        )
        self._step += 1
        return a

    # -- maths -----------------------------------------------------------------------------
    def target_samples(self, latent: Tensor) -> Tensor:
        """The samples SIGReg sees, time-major: ``[T, N, D]`` (latent or residual), in float32.

        The cast comes first: under bf16 autocast the centring ``z - z_bar`` would otherwise round
        the mean and the difference to bf16, and as ``z_bar`` grows relative to ``r`` that rounding
        becomes a large part of ``r``. (float64 latents stay float64.)
        """
        if latent.dim() < 3:
            raise ValueError(
                f"SIGRegLoss expects latents [*B, T, D] (a time axis at dim -2); got "
                f"{tuple(latent.shape)}. For a batch without time axis pass latent.unsqueeze(-2)."
            )
        *_, t, d = latent.shape
        z = latent.reshape(-1, t, d).to(_compute_dtype(latent))  # [N, T, D]
        if self.config.target == "residual":
            z = temporal_residual(z, self.config.window, centering=self.config.centering)
        return z.transpose(0, 1)  # [T, N, D]

    def statistic(self, latent: Tensor, directions: Tensor | None = None) -> Tensor:
        """The SIGReg value of ``latent [*B, T, D]`` (draws directions unless given)."""
        x = self.target_samples(latent)
        if directions is None:
            directions = self.draw_directions(x.shape[-1], latent.device)
        cfg = self.config
        return sigreg_statistic(x, directions, knots=cfg.knots, t_max=cfg.t_max, group=self.group)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Compute ``loss_sigreg`` (weighted) and ``sigreg`` (detached) from ``tensordict``."""
        value = self.statistic(tensordict.get(self.tensor_keys.latent))
        return TensorDict(
            {"loss_sigreg": self.config.weight * value, "sigreg": value.detach()}, batch_size=[]
        )
