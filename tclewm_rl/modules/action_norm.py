"""Standardisation of frame-skip-stacked actions with dataset statistics kept as buffers."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["StackedActionStandardizer"]


class StackedActionStandardizer(nn.Module):
    """Z-scores frame-skip-stacked actions ``[*, T, k·A]`` with per-dimension stats ``[A]``.

    The statistics are buffers, so they live in the checkpoint beside the weights and training,
    evaluation and analysis standardise identically (STYLE: statistics travel with the weights).

    Examples:
        >>> norm = StackedActionStandardizer(torch.zeros(7), 2 * torch.ones(7))
        >>> norm(torch.full((2, 4, 28), 4.0)).unique()
        tensor([2.])
    """

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, mean: torch.Tensor, std: torch.Tensor, *, min_std: float = 1e-6):
        super().__init__()
        mean = torch.as_tensor(mean, dtype=torch.float32).reshape(-1)
        std = torch.as_tensor(std, dtype=torch.float32).reshape(-1)
        if mean.shape != std.shape:
            raise ValueError(f"mean {tuple(mean.shape)} and std {tuple(std.shape)} must match")
        self.register_buffer("mean", mean)
        self.register_buffer("std", torch.where(std < min_std, torch.ones_like(std), std))

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        a = self.mean.numel()
        if action.shape[-1] % a:
            raise ValueError(f"action last dim {action.shape[-1]} is not a multiple of the {a}-D action")
        shaped = action.unflatten(-1, (-1, a))  # [*, T, k, A]
        return ((shaped - self.mean) / self.std).flatten(-2)
