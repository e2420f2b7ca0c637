"""Data-parallel helpers for SIGReg: an autograd-aware all-reduce and rank-consistent seeds.

SIGReg is not a per-sample loss: the Epps-Pulley statistic is a function of the batch's empirical
characteristic function, ``EP = N * sum_k w_k |mean_n exp(i t_k x_n) - phi(t_k)|^2``. Under data
parallelism each rank holds ``N_r`` of the ``N = sum_r N_r`` samples, and averaging the per-rank EP
values is *not* the EP of the global batch (it is biased: the empirical characteristic function of
a small shard is noisier). The exact global value needs the global means, i.e. the sums
``sum_n cos(t_k x_n)``, ``sum_n sin(t_k x_n)`` and the count ``N`` summed over ranks. That is what
:func:`all_reduce_sum` does, differentiably.

Gradient convention (the one :class:`torch.nn.parallel.DistributedDataParallel` expects): the
backward of the sum is again a sum over ranks. Every rank computes the same global loss ``L``, so
the gradient that reaches rank ``r``'s samples is ``world_size * dL/dx_r``; DDP then *averages*
parameter gradients over ranks, which gives exactly ``sum_r dL/dx_r * dx_r/dtheta`` = the gradient
of the single-process loss on the concatenated batch. (With an identity backward the SIGReg
gradient would come out ``world_size`` times too small after DDP's averaging.) If you reduce
gradients yourself with a *sum* instead of DDP's mean, divide the SIGReg term by the world size.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
from torch import Tensor

__all__ = ["all_reduce_sum", "broadcast_ints", "is_distributed", "world_size"]


def is_distributed(group=None) -> bool:
    """Whether ``torch.distributed`` is initialised with more than one rank (in ``group``)."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size(group) > 1


def world_size(group=None) -> int:
    """Number of ranks in ``group`` (1 when ``torch.distributed`` is not initialised)."""
    return dist.get_world_size(group) if dist.is_available() and dist.is_initialized() else 1


class _AllReduceSum(torch.autograd.Function):
    """``y = sum over ranks of x``; backward: ``dx = sum over ranks of dy`` (see the module doc)."""

    @staticmethod
    def forward(ctx, x: Tensor, group) -> Tensor:
        ctx.group = group
        y = x.contiguous().clone()
        dist.all_reduce(y, op=dist.ReduceOp.SUM, group=group)
        return y

    @staticmethod
    def backward(ctx, grad: Tensor):
        g = grad.contiguous().clone()
        dist.all_reduce(g, op=dist.ReduceOp.SUM, group=ctx.group)
        return g, None


def all_reduce_sum(x: Tensor, group=None) -> Tensor:
    """Differentiable sum of ``x`` over the ranks of ``group``; ``x`` itself when not distributed.

    The input is not modified (the reduction works on a copy). Every rank must call it in the same
    order with tensors of the same shape, as for any collective.

    Examples:
        >>> x = torch.ones(3, requires_grad=True)
        >>> all_reduce_sum(x) is x  # single process: a no-op
        True
    """
    if not is_distributed(group):
        return x
    return _AllReduceSum.apply(x, group)


def broadcast_ints(values: list[int], src: int = 0, group=None) -> list[int]:
    """Rank ``src``'s integers on every rank (used to share SIGReg's seed and step counter).

    Examples:
        >>> broadcast_ints([7, 3])  # single process: returned unchanged
        [7, 3]
    """
    if not is_distributed(group):
        return list(values)
    backend = dist.get_backend(group)
    device = torch.device("cuda", torch.cuda.current_device()) if backend == "nccl" else torch.device("cpu")
    t = torch.tensor(values, dtype=torch.int64, device=device)
    dist.broadcast(t, src=src, group=group)
    return [int(v) for v in t.tolist()]
