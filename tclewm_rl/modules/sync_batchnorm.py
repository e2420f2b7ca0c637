"""BatchNorm whose training-mode statistics are those of the global batch under data parallelism.

The LeWM projectors (encoder and predictor) normalise with ``BatchNorm1d``. Under
``DistributedDataParallel`` a plain BatchNorm takes its mean and variance over the rank's own
shard, so a 2-rank step is *not* the single-process step on the concatenated batch: the
normalisation, its gradient and the running statistics all differ. ``torch.nn.SyncBatchNorm``
fixes that on GPUs only (torch 2.13 raises ``"SyncBatchNorm expected input tensor to be on GPU"``
for CPU inputs, i.e. under gloo), so this module provides the same thing for every backend:

- training mode, ``torch.distributed`` initialised with > 1 rank: the per-channel sum and count,
  then the sum of squared deviations from the global mean, are summed over ranks with an
  autograd-aware all-reduce (backward: a sum over ranks, the convention DDP's gradient averaging
  expects; see :mod:`tclewm_rl.losses.distributed`). The input is normalised with the global
  (biased) variance; the running variance gets the unbiased one, with the global count, as
  ``BatchNorm1d`` would on the concatenated batch;
- otherwise (one process, or eval mode with running statistics): exactly ``BatchNorm1d.forward``.

:func:`convert_sync_batchnorm` swaps every ``BatchNorm1d`` of a model for this class in place,
keeping parameters and buffers (the state-dict keys do not change, so checkpoints are unaffected).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from tclewm_rl.losses.distributed import all_reduce_sum, is_distributed

__all__ = ["GlobalBatchNorm1d", "check_against_batchnorm", "convert_sync_batchnorm"]


class GlobalBatchNorm1d(nn.BatchNorm1d):
    """``BatchNorm1d`` that normalises training batches with statistics over all ranks.

    Identical to ``nn.BatchNorm1d`` in a single process (it calls the same code). Input ``[N, C]``
    or ``[N, C, L]``; every rank must call it in the same order (it runs two collectives).

    Args:
        num_features, eps, momentum, affine, track_running_stats: as for ``nn.BatchNorm1d``.
        process_group: the ranks whose batches are pooled (default: all).

    Examples:
        >>> bn, ref = GlobalBatchNorm1d(4), nn.BatchNorm1d(4)
        >>> x = torch.randn(8, 4)
        >>> torch.equal(bn(x), ref(x)), torch.equal(bn.running_var, ref.running_var)
        (True, True)
    """

    def __init__(self, *args, process_group=None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.process_group = process_group

    def forward(self, input: Tensor) -> Tensor:
        # Same rule as torch's SyncBatchNorm: pool only batch statistics of training mode.
        batch_stats = self.training or (self.running_mean is None and self.running_var is None)
        if not (batch_stats and self.training and is_distributed(self.process_group)):
            return super().forward(input)
        self._check_input_dim(input)
        dims = [0] if input.dim() == 2 else [0, 2]  # all but the channel dim
        shape = [1, -1] if input.dim() == 2 else [1, -1, 1]
        x = input.to(torch.promote_types(input.dtype, torch.float32))  # fp32 at least (bf16 autocast)
        n_local = torch.full((1,), x.numel() // x.shape[1], dtype=x.dtype, device=x.device)
        # Two passes (sum and count, then squared deviations from the global mean) rather than
        # E[x^2] - E[x]^2, which cancels badly in fp32.
        total = all_reduce_sum(torch.cat([x.sum(dims), n_local]), self.process_group)  # [C + 1]
        count = total[-1].detach()
        if float(count) < 2:
            raise ValueError(f"Expected more than 1 value per channel over all ranks, got {int(count)}")
        mean = total[:-1] / count  # [C]
        sq_dev = all_reduce_sum((x - mean.view(shape)).square().sum(dims), self.process_group)
        var = sq_dev / count  # [C], biased: what normalises the batch
        if self.track_running_stats:
            self.num_batches_tracked.add_(1)
            factor = 1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
            with torch.no_grad():
                self.running_mean.lerp_(mean.detach().to(self.running_mean.dtype), factor)
                unbiased = sq_dev.detach() / (count - 1)
                self.running_var.lerp_(unbiased.to(self.running_var.dtype), factor)
        y = (x - mean.view(shape)) * torch.rsqrt(var + self.eps).view(shape)
        if self.affine:
            y = torch.addcmul(self.bias.view(shape).to(y.dtype), y, self.weight.view(shape).to(y.dtype))
        return y.to(input.dtype)  # as BatchNorm1d: the input's dtype (bf16 under autocast)

    @classmethod
    def from_batchnorm(cls, bn: nn.BatchNorm1d, process_group=None) -> GlobalBatchNorm1d:
        """A ``GlobalBatchNorm1d`` sharing ``bn``'s parameters and buffers (same tensors)."""
        new = cls(
            bn.num_features,
            eps=bn.eps,
            momentum=bn.momentum,
            affine=bn.affine,
            track_running_stats=bn.track_running_stats,
            process_group=process_group,
        )
        if bn.affine:
            new.weight, new.bias = bn.weight, bn.bias
        new.running_mean, new.running_var = bn.running_mean, bn.running_var
        new.num_batches_tracked = bn.num_batches_tracked
        new.train(bn.training)
        return new


def convert_sync_batchnorm(module: nn.Module, process_group=None) -> nn.Module:
    """Replace every ``nn.BatchNorm1d`` inside ``module`` by a :class:`GlobalBatchNorm1d`, in place.

    Parameters and buffers are kept (the same tensors), so the state dict is unchanged. Returns
    ``module`` (or the replacement, when ``module`` itself is a ``BatchNorm1d``). Other norms are
    left alone; a ``BatchNorm2d``/``3d`` (none in this package) is refused rather than silently
    kept per-rank.

    Examples:
        >>> net = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4))
        >>> keys = list(net.state_dict())
        >>> net = convert_sync_batchnorm(net)
        >>> type(net[1]).__name__, list(net.state_dict()) == keys
        ('GlobalBatchNorm1d', True)
    """
    if isinstance(module, GlobalBatchNorm1d):
        return module
    if isinstance(module, nn.BatchNorm1d):
        return GlobalBatchNorm1d.from_batchnorm(module, process_group)
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(module, nn.SyncBatchNorm):
        raise TypeError(
            f"convert_sync_batchnorm handles BatchNorm1d only, got {type(module).__name__}; "
            "use torch.nn.SyncBatchNorm.convert_sync_batchnorm for 2-D/3-D BatchNorm on GPUs"
        )
    for name, child in module.named_children():
        new = convert_sync_batchnorm(child, process_group)
        if new is not child:
            setattr(module, name, new)
    return module


def check_against_batchnorm(rank: int, world_size: int = 2, device: torch.device | str = "cpu") -> None:
    """Raise ``AssertionError`` unless, on this rank of an initialised ``world_size``-rank process
    group, :class:`GlobalBatchNorm1d` over unequal shards equals ``nn.BatchNorm1d`` on the
    concatenated batch: outputs, input gradients, running statistics (momentum 0.1 and None, [N, C]
    and [N, C, L], two steps) and the weight gradients after DDP's sum over ranks, in float64.

    The distributed check of ``tests/trainers/test_data_parallel.py`` (gloo, CPU) and of
    ``scripts/gpu_check.sh`` (NCCL, one GPU per rank) in one place.
    """
    import torch.distributed as dist

    device = torch.device(device)
    g = torch.Generator().manual_seed(2)
    n = 4 * world_size  # rank 0 takes 1 row more than an equal share, the last rank 1 fewer
    bounds = [0, *(n // world_size * (r + 1) + (1 if r < world_size - 1 else 0) for r in range(world_size))]
    bounds[-1] = n
    part = slice(bounds[rank], bounds[rank + 1])
    for shape, momentum in (((n, 3), 0.1), ((n, 3, 2), None)):
        x_full = (torch.randn(*shape, generator=g, dtype=torch.float64) * 2 + 1).to(device)
        w = torch.randn(shape, generator=g, dtype=torch.float64).to(device)  # a non-trivial upstream gradient
        ref = nn.BatchNorm1d(3, momentum=momentum).double().to(device)
        x_ref = x_full.clone().requires_grad_()
        for _ in range(2):  # twice: the cumulative average (momentum None) counts steps
            y_ref = ref(x_ref)
        (y_ref * w).sum().backward()
        bn = GlobalBatchNorm1d(3, momentum=momentum).double().to(device)
        x = x_full[part].clone().requires_grad_()
        for _ in range(2):
            y = bn(x)
        (y * w[part]).sum().backward()
        close = dict(rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(y, y_ref[part], **close)
        torch.testing.assert_close(x.grad, x_ref.grad[part], **close)  # the sum's backward is exact here
        for k, v in bn.state_dict().items():
            torch.testing.assert_close(v, ref.state_dict()[k], **close, msg=lambda m, k=k: f"{k}: {m}")
        grads = torch.cat([bn.weight.grad, bn.bias.grad])
        dist.all_reduce(grads)  # what DDP's reduction sums (then divides by the world size)
        torch.testing.assert_close(grads, torch.cat([ref.weight.grad, ref.bias.grad]), **close)
