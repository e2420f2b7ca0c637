"""Monte Carlo analysis of the Raw LeWM objective on a projected mixture model (paper, Sec. 3.2
and appendix "Monte Carlo Analysis Details"; Fig. 2(a, b)).

Along one random projection direction the latent is ``x = c + eps``: ``c`` is shared by the
W = 4 frames of a temporal window (a balanced K-component mixture with zero within-component
spread, tau = 0) and ``eps`` is independent within-window variation. The surrogate objective is

    L_Raw^MC(v_c, v_eps) = v_eps + lambda * EP(x),        lambda = 0.09,

with ``v_eps`` standing in for the prediction loss and EP the Epps-Pulley statistic of the N = 128
projected samples of one batch (:func:`tclewm_rl.losses.sigreg.epps_pulley`, which carries the
factor N, as SIGReg does in training). EP is averaged over M = 400 centre layouts x R = 20 batches;
the same layouts, window-to-component assignments and Gaussian draws are reused at every grid cell
(paired design), so the landscape is smooth and cell differences carry no sampling noise of their
own.

Two numerically equivalent evaluators are provided for the heat map:

- ``method="direct"`` materialises ``x`` for every cell and calls ``epps_pulley`` on it
  (~2.2e9 samples for the full grid: minutes on one core);
- ``method="factorized"`` (default) uses that with tau = 0 the empirical characteristic function
  splits over components, ``phi_hat(t) = 1/N sum_k exp(i t sqrt(v_c) mu_k) S_k(t sqrt(v_eps))``
  with ``S_k(u) = sum_{n in k} exp(i u xi_n)``, so the trigonometric work is done once per
  ``v_eps`` and the ``v_c`` axis costs one small matrix product. It uses the project's
  ``ep_knots_and_weights`` and agrees with ``epps_pulley`` to float32 round-off;
  :func:`run_monte_carlo` re-evaluates a few cells with ``epps_pulley`` and records the largest
  difference.

Fig. 2(b) (Delta EP vs v_c at v_eps = 1.30, for x and for its temporally centred residual) is always
computed directly with ``epps_pulley`` and ``temporal_residual``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field

import torch
from torch import Tensor
from tqdm.auto import tqdm

from tclewm_rl.losses.sigreg import ep_knots_and_weights, epps_pulley, temporal_residual

__all__ = [
    "MonteCarloConfig",
    "MonteCarloDraws",
    "MonteCarloResult",
    "grid_values",
    "sample_draws",
    "mc_samples",
    "ep_grid",
    "ep_curve",
    "run_monte_carlo",
]

log = logging.getLogger(__name__)


def grid_values(start: float, stop: float, step: float) -> list[float]:
    """Inclusive arithmetic grid ``start, start + step, ..., stop`` without float drift.

    Examples:
        >>> grid_values(0.0, 0.3, 0.1)
        [0.0, 0.1, 0.2, 0.3]
        >>> len(grid_values(0.05, 2.5, 0.05))
        50
    """
    if not step > 0:
        raise ValueError(f"{step=} must be > 0")
    if stop < start:
        raise ValueError(f"grid stop={stop} must be >= start={start}")
    n = int(math.floor((stop - start) / step + 1e-9)) + 1
    return [round(start + i * step, 10) for i in range(n)]


@dataclass
class MonteCarloConfig:
    """Protocol of the paper's Monte Carlo analysis (defaults = the paper's values).

    Attributes:
        n_components: K, mixture components (= tasks per LIBERO suite).
        n_samples: N, projected samples per batch (the batch size).
        window: W, samples per temporal window; each window is assigned one component.
        n_layouts: M, random centre layouts (centres ~ U(-1, 1), centred, unit variance).
        n_batches: R, finite-batch realisations per layout.
        var_c: (start, stop, step) of the persistent-variance grid v_c = var(c_0).
        var_eps: (start, stop, step) of the within-window-variance grid v_eps = var(eta).
        lam: SIGReg weight lambda in ``L = v_eps + lam * EP(x)``.
        fig_b_var_eps: v_eps at which Fig. 2(b) sweeps v_c.
        knots, t_max: EP quadrature (as ``epps_pulley``).
        seed: seed of the paired draws.
        chunk: batches (of the M * R) processed together; bounds memory, not the result.

    Examples:
        >>> cfg = MonteCarloConfig()
        >>> len(cfg.var_c_grid), len(cfg.var_eps_grid), cfg.n_layouts * cfg.n_batches
        (43, 50, 8000)
        >>> MonteCarloConfig(n_samples=130)
        Traceback (most recent call last):
        ...
        ValueError: n_samples=130 must be a multiple of window=4 (whole windows per batch)
    """

    n_components: int = 10
    n_samples: int = 128
    window: int = 4
    n_layouts: int = 400
    n_batches: int = 20
    var_c: tuple[float, float, float] = (0.0, 4.2, 0.1)
    var_eps: tuple[float, float, float] = (0.05, 2.5, 0.05)
    lam: float = 0.09
    fig_b_var_eps: float = 1.30
    knots: int = 17
    t_max: float = 3.0
    seed: int = 0
    chunk: int = 200
    var_c_grid: list[float] = field(init=False, repr=False)
    var_eps_grid: list[float] = field(init=False, repr=False)

    def __post_init__(self):
        if self.n_components < 2:
            raise ValueError(f"n_components={self.n_components} must be >= 2 (a mixture)")
        if self.window < 2:
            raise ValueError(f"window={self.window} must be >= 2 (W = 1 has no centred residual)")
        if self.n_samples % self.window:
            raise ValueError(
                f"n_samples={self.n_samples} must be a multiple of window={self.window} "
                "(whole windows per batch)"
            )
        for name in ("n_layouts", "n_batches", "chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        self.var_c = tuple(float(v) for v in self.var_c)
        self.var_eps = tuple(float(v) for v in self.var_eps)
        if len(self.var_c) != 3 or len(self.var_eps) != 3:
            raise ValueError(f"var_c={self.var_c} and var_eps={self.var_eps} must be (start, stop, step)")
        self.var_c_grid = grid_values(*self.var_c)
        self.var_eps_grid = grid_values(*self.var_eps)
        if self.var_c_grid[0] < 0:
            raise ValueError(f"var_c={self.var_c} must start at >= 0 (a variance)")
        if self.var_eps_grid[0] <= 0:
            raise ValueError(f"var_eps={self.var_eps} must start at > 0")
        if not self.fig_b_var_eps > 0:
            raise ValueError(f"fig_b_var_eps={self.fig_b_var_eps} must be > 0")
        if self.lam < 0:
            raise ValueError(f"lam={self.lam} must be >= 0")


@dataclass
class MonteCarloDraws:
    """The paired random draws, reused at every grid cell.

    Attributes:
        centres: normalised centres ``mu_hat`` [M, K] (zero mean, unit variance per layout).
        assign: component of every sample [M, R, N] (constant within each window of W).
        xi: standard-normal within-window draws [M, R, N].
    """

    centres: Tensor
    assign: Tensor
    xi: Tensor

    @property
    def shape(self) -> tuple[int, int, int]:
        """(M, R, N)."""
        return tuple(self.xi.shape)


def sample_draws(cfg: MonteCarloConfig) -> MonteCarloDraws:
    """Draw the layouts, window assignments and Gaussian samples of ``cfg`` (seeded).

    Each window picks its component uniformly at random (balanced mixture, weights 1/K).

    Examples:
        >>> d = sample_draws(MonteCarloConfig(n_layouts=3, n_batches=2, n_samples=8))
        >>> d.centres.shape, d.assign.shape, d.xi.shape
        (torch.Size([3, 10]), torch.Size([3, 2, 8]), torch.Size([3, 2, 8]))
        >>> bool(torch.allclose(d.centres.pow(2).mean(-1), torch.ones(3)))
        True
    """
    g = torch.Generator().manual_seed(cfg.seed)
    m, r, n, w, k = cfg.n_layouts, cfg.n_batches, cfg.n_samples, cfg.window, cfg.n_components
    raw = torch.rand(m, k, generator=g, dtype=torch.float64) * 2 - 1  # U(-1, 1)
    raw = raw - raw.mean(-1, keepdim=True)
    centres = raw / raw.pow(2).mean(-1, keepdim=True).sqrt()  # (1/K) sum mu^2 = 1
    win_assign = torch.randint(0, k, (m, r, n // w), generator=g)
    assign = win_assign.repeat_interleave(w, dim=-1)  # [M, R, N]
    xi = torch.randn(m, r, n, generator=g, dtype=torch.float64)
    return MonteCarloDraws(centres=centres.float(), assign=assign, xi=xi.float())


def mc_samples(draws: MonteCarloDraws, var_c: float, var_eps: float) -> Tensor:
    """Projected samples ``x = sqrt(v_c) mu_hat[assign] + sqrt(v_eps) xi``, shape [M, R, N].

    Examples:
        >>> d = sample_draws(MonteCarloConfig(n_layouts=2, n_batches=1, n_samples=8))
        >>> x = mc_samples(d, 0.0, 1.0)
        >>> bool(torch.equal(x, d.xi))
        True
    """
    mu = torch.gather(draws.centres.unsqueeze(1).expand(-1, draws.assign.shape[1], -1), 2, draws.assign)
    return math.sqrt(var_c) * mu + math.sqrt(var_eps) * draws.xi


def _as_columns(x: Tensor) -> Tensor:
    """[M, R, N] -> [N, M*R]: samples along dim -2, batches as EP's independent problems."""
    return x.reshape(-1, x.shape[-1]).T


def ep_curve(
    draws: MonteCarloDraws,
    var_c: list[float],
    var_eps: float,
    *,
    residual: bool = False,
    window: int = 4,
    knots: int = 17,
    t_max: float = 3.0,
) -> Tensor:
    """Mean EP over all batches at ``(v, var_eps)`` for each ``v`` in ``var_c``, computed directly
    with ``epps_pulley`` (on ``x``, or on its temporally centred residual when ``residual``).

    Returns:
        [len(var_c)] mean EP statistic.
    """
    out = []
    for vc in var_c:
        x = _as_columns(mc_samples(draws, vc, var_eps))  # [N, M*R]
        if residual:
            x = temporal_residual(x, window)  # windows of W consecutive samples along N
        out.append(epps_pulley(x, knots=knots, t_max=t_max).mean())
    return torch.stack(out)


def _ep_grid_direct(draws, var_c, var_eps, knots, t_max, progress):
    ep = torch.empty(len(var_c), len(var_eps))
    cells = [(i, j) for i in range(len(var_c)) for j in range(len(var_eps))]
    for i, j in tqdm(cells, desc="MC grid (direct)", disable=not progress, mininterval=2):
        x = _as_columns(mc_samples(draws, var_c[i], var_eps[j]))
        ep[i, j] = epps_pulley(x, knots=knots, t_max=t_max).mean()
    return ep


def _ep_grid_factorized(draws, var_c, var_eps, knots, t_max, chunk, progress):
    m, r, n = draws.shape
    k = draws.centres.shape[-1]
    t, w = ep_knots_and_weights(knots, t_max)  # [Q]
    phi = torch.exp(-0.5 * t**2)  # [Q]
    a = torch.tensor(var_c, dtype=torch.float32).sqrt()  # [C]
    b = torch.tensor(var_eps, dtype=torch.float32).sqrt()  # [E]
    n_c, n_e, q = len(var_c), len(var_eps), knots
    u = (b[:, None] * t[None, :]).reshape(-1)  # [E*Q], frequency seen by xi
    # Centre phases per layout: theta[m, q, c, k] = t_q sqrt(v_c) mu_hat[m, k]
    theta = t[None, :, None, None] * a[None, None, :, None] * draws.centres[:, None, None, :]
    cos_c, sin_c = theta.cos(), theta.sin()  # [M, Q, C, K]
    xi = draws.xi.reshape(m * r, n)
    onehot = torch.nn.functional.one_hot(draws.assign.reshape(m * r, n), k).float()  # [B, N, K]
    layout = torch.arange(m).repeat_interleave(r)  # batch -> layout
    total = torch.zeros(n_c, n_e, dtype=torch.float64)
    starts = range(0, m * r, chunk)
    for s in tqdm(starts, desc="MC grid (factorized)", disable=not progress, mininterval=2):
        sl = slice(s, min(s + chunk, m * r))
        arg = xi[sl, :, None] * u  # [B, N, E*Q]
        oh_t = onehot[sl].transpose(1, 2)  # [B, K, N]
        # S_k(u) = sum_{n in k} exp(i u xi_n), per batch, component, (E, Q)
        s_re = (oh_t @ arg.cos()).reshape(-1, k, n_e, q).permute(0, 3, 1, 2)  # [B, Q, K, E]
        s_im = (oh_t @ arg.sin()).reshape(-1, k, n_e, q).permute(0, 3, 1, 2)
        cc, sc = cos_c[layout[sl]], sin_c[layout[sl]]  # [B, Q, C, K]
        re = (cc @ s_re - sc @ s_im) / n  # [B, Q, C, E]
        im = (cc @ s_im + sc @ s_re) / n
        err = (re - phi[None, :, None, None]) ** 2 + im**2
        ep = n * torch.einsum("bqce,q->bce", err, w)  # [B, C, E]
        total += ep.sum(0, dtype=torch.float64)
    return (total / (m * r)).float()


def ep_grid(
    draws: MonteCarloDraws,
    var_c: list[float],
    var_eps: list[float],
    *,
    method: str = "factorized",
    knots: int = 17,
    t_max: float = 3.0,
    chunk: int = 200,
    progress: bool = False,
) -> Tensor:
    """Mean EP statistic of ``x`` over all M * R batches at every ``(v_c, v_eps)`` cell.

    Args:
        draws: paired draws from :func:`sample_draws`.
        var_c, var_eps: grid values.
        method: ``"factorized"`` (fast, exact up to round-off) or ``"direct"`` (``epps_pulley``).
        chunk: batches per step of the factorized evaluator.

    Returns:
        [len(var_c), len(var_eps)] mean EP.

    Examples:
        >>> d = sample_draws(MonteCarloConfig(n_layouts=4, n_batches=2))
        >>> fast = ep_grid(d, [0.0, 0.5], [0.2, 1.0])
        >>> slow = ep_grid(d, [0.0, 0.5], [0.2, 1.0], method="direct")
        >>> bool(torch.allclose(fast, slow, rtol=1e-4, atol=1e-4))
        True
    """
    if method == "factorized":
        return _ep_grid_factorized(draws, var_c, var_eps, knots, t_max, chunk, progress)
    if method == "direct":
        return _ep_grid_direct(draws, var_c, var_eps, knots, t_max, progress)
    raise ValueError(f"{method=} is not one of 'factorized', 'direct'")


@dataclass
class MonteCarloResult:
    """Everything :func:`run_monte_carlo` measured.

    Attributes:
        config: the protocol.
        method: heat-map evaluator.
        var_c, var_eps: grid axes.
        ep: [C, E] mean EP(x); loss: [C, E] ``v_eps + lam * ep``.
        argmin_var_c, argmin_var_eps, min_loss: location and value of the loss minimum.
        fig_b_var_c: v_c axis of Fig. 2(b) (``var_c``, with 0 prepended if missing);
        ep_latent_b, ep_residual_b: mean EP of x and of its centred residual at v_eps = fig_b_var_eps.
        delta_ep_latent, delta_ep_residual: the same minus their value at v_c = 0.
        crosscheck_max_abs: largest |factorized - epps_pulley| over re-evaluated cells (0 for direct).
        seconds: wall time per stage and in total.
    """

    config: MonteCarloConfig
    method: str
    var_c: list[float]
    var_eps: list[float]
    ep: Tensor
    loss: Tensor
    argmin_var_c: float
    argmin_var_eps: float
    min_loss: float
    fig_b_var_c: list[float]
    ep_latent_b: Tensor
    ep_residual_b: Tensor
    delta_ep_latent: Tensor
    delta_ep_residual: Tensor
    crosscheck_max_abs: float
    seconds: dict[str, float]

    def to_json(self) -> dict:
        """JSON-ready dict; keys ``argmin`` and ``fig_b`` are fixed by docs/design.md."""
        cfg = {k: v for k, v in asdict(self.config).items() if k not in ("var_c_grid", "var_eps_grid")}
        return {
            "argmin": {"var_c": self.argmin_var_c, "var_eps": self.argmin_var_eps},
            "min_loss": self.min_loss,
            "fig_b": {
                "var_eps": self.config.fig_b_var_eps,
                "var_c": list(self.fig_b_var_c),
                "delta_ep_latent": self.delta_ep_latent.tolist(),
                "delta_ep_residual": self.delta_ep_residual.tolist(),
                "ep_latent": self.ep_latent_b.tolist(),
                "ep_residual": self.ep_residual_b.tolist(),
            },
            "grid": {
                "var_c": list(self.var_c),
                "var_eps": list(self.var_eps),
                "loss": self.loss.tolist(),  # [len(var_c)][len(var_eps)]
                "ep": self.ep.tolist(),
            },
            "method": self.method,
            "crosscheck_max_abs_ep": self.crosscheck_max_abs,
            "config": cfg,
            "seconds": self.seconds,
        }


def run_monte_carlo(
    cfg: MonteCarloConfig, *, method: str = "factorized", progress: bool = False, crosscheck: int = 4
) -> MonteCarloResult:
    """Run the whole protocol: heat map of ``L = v_eps + lam * EP(x)``, its minimum, Fig. 2(b).

    Args:
        cfg: protocol.
        method: heat-map evaluator, see :func:`ep_grid`.
        progress: show tqdm bars.
        crosscheck: number of heat-map cells re-evaluated with ``epps_pulley`` (factorized only).

    Examples:
        >>> cfg = MonteCarloConfig(n_layouts=2, n_batches=2, var_c=(0, 1, 0.5), var_eps=(0.25, 1.3, 0.35))
        >>> res = run_monte_carlo(cfg)
        >>> res.loss.shape, res.delta_ep_residual.abs().max().item() < 1e-4
        (torch.Size([3, 4]), True)
    """
    t0 = time.perf_counter()
    draws = sample_draws(cfg)
    t1 = time.perf_counter()
    var_c, var_eps = cfg.var_c_grid, cfg.var_eps_grid
    kw = dict(knots=cfg.knots, t_max=cfg.t_max)
    ep = ep_grid(draws, var_c, var_eps, method=method, chunk=cfg.chunk, progress=progress, **kw)
    t2 = time.perf_counter()
    loss = torch.tensor(var_eps)[None, :] + cfg.lam * ep
    i, j = divmod(int(torch.argmin(loss)), loss.shape[1])
    check = 0.0
    if method == "factorized" and crosscheck > 0:
        # Corners, the minimum and the centre: the fast path must match epps_pulley there.
        cand = [(i, j), (0, 0), (len(var_c) - 1, len(var_eps) - 1), (len(var_c) // 2, len(var_eps) // 2)]
        for ci, cj in list(dict.fromkeys(cand))[:crosscheck]:
            ref = ep_curve(draws, [var_c[ci]], var_eps[cj], **kw)[0]
            check = max(check, abs(float(ref) - float(ep[ci, cj])))
        log.info("factorized EP vs epps_pulley: max |diff| = %.2e", check)
    t3 = time.perf_counter()
    b_var_c = var_c if var_c[0] == 0 else [0.0, *var_c]  # Delta EP is relative to v_c = 0
    ep_lat = ep_curve(draws, b_var_c, cfg.fig_b_var_eps, **kw)
    ep_res = ep_curve(draws, b_var_c, cfg.fig_b_var_eps, residual=True, window=cfg.window, **kw)
    t4 = time.perf_counter()
    seconds = {
        "draws": t1 - t0,
        "heatmap": t2 - t1,
        "crosscheck": t3 - t2,
        "fig_b": t4 - t3,
        "total": t4 - t0,
    }
    log.info(
        "MC minimum L=%.4f at var_c=%.2f var_eps=%.2f (%.1f s)", loss[i, j], var_c[i], var_eps[j], t4 - t0
    )
    return MonteCarloResult(
        config=cfg,
        method=method,
        var_c=var_c,
        var_eps=var_eps,
        ep=ep,
        loss=loss,
        argmin_var_c=var_c[i],
        argmin_var_eps=var_eps[j],
        min_loss=float(loss[i, j]),
        fig_b_var_c=list(b_var_c),
        ep_latent_b=ep_lat,
        ep_residual_b=ep_res,
        delta_ep_latent=ep_lat - ep_lat[0],
        delta_ep_residual=ep_res - ep_res[0],
        crosscheck_max_abs=check,
        seconds=seconds,
    )
