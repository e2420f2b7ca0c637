"""Attention rollout (Abnar & Zuidema 2020, arXiv:2005.00928) for ViT encoders.

Per block the head-fused attention ``A`` (rows = queries, each summing to 1) is mixed with the
identity for the residual connection, ``A' = (A + I) / 2``, rows are renormalised, and the blocks are
multiplied from the last to the first, ``R = A'_L ... A'_1``. Row ``cls`` of ``R`` over the patch
tokens, reshaped to the patch grid, says how much each patch flowed into the CLS token.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = ["rollout_matrix", "attention_rollout", "upsample_map"]


def _fuse_heads(a: Tensor, head_fusion: str) -> Tensor:
    if head_fusion == "mean":
        return a.mean(dim=-3)
    if head_fusion == "max":
        return a.amax(dim=-3)
    if head_fusion == "min":
        return a.amin(dim=-3)
    raise ValueError(f"{head_fusion=} is not one of 'mean', 'max', 'min'")


def rollout_matrix(
    attentions: Sequence[Tensor], *, head_fusion: str = "mean", residual: bool = True
) -> Tensor:
    """Token-to-token rollout ``R = A'_L ... A'_1`` [..., N, N] from per-block maps [..., heads, N, N].

    Examples:
        >>> a = torch.full((1, 2, 2), 0.5)  # one block, one head, 2 tokens, uniform attention
        >>> rollout_matrix([a])
        tensor([[0.7500, 0.2500],
                [0.2500, 0.7500]])
    """
    if len(attentions) == 0:
        raise ValueError("attention_rollout needs at least one block's attention map")
    out = None
    for i, a in enumerate(attentions):
        a = torch.as_tensor(a)
        if a.dim() < 3 or a.shape[-1] != a.shape[-2]:
            raise ValueError(f"block {i}: expected attention [..., heads, N, N]; got {tuple(a.shape)}")
        a = _fuse_heads(a.double(), head_fusion)  # [..., N, N]
        if residual:
            a = a + torch.eye(a.shape[-1], dtype=a.dtype)
        a = a / a.sum(dim=-1, keepdim=True)
        out = a if out is None else a @ out
    return out.float()


def attention_rollout(
    attentions: Sequence[Tensor],
    *,
    head_fusion: str = "mean",
    residual: bool = True,
    cls_index: int = 0,
    num_prefix_tokens: int = 1,
    grid: tuple[int, int] | None = None,
) -> Tensor:
    """CLS-token attention rollout over the patch grid.

    Args:
        attentions: one map per block, each [..., heads, N, N] (softmax rows, queries x keys), in
            block order (first block first).
        head_fusion: how heads are fused per block ("mean" as in the paper; "max", "min").
        residual: add the identity for the skip connection before renormalising.
        cls_index: token whose row is read out.
        num_prefix_tokens: tokens before the patches (CLS, registers); they are dropped from the map.
        grid: (gh, gw) of the patches; default square.

    Returns:
        [..., gh, gw] rollout weights of the CLS token on each patch.

    Examples:
        >>> n = 1 + 4  # CLS + 2x2 patches; CLS attends only to patch 3, patches to themselves
        >>> a = torch.eye(n); a[0] = 0; a[0, 4] = 1
        >>> attention_rollout([a[None]], residual=False)
        tensor([[0., 0.],
                [0., 1.]])
    """
    r = rollout_matrix(attentions, head_fusion=head_fusion, residual=residual)
    n_patch = r.shape[-1] - num_prefix_tokens
    if grid is None:
        side = math.isqrt(n_patch)
        if side * side != n_patch:
            raise ValueError(f"{n_patch} patch tokens are not a square grid; pass grid=(gh, gw)")
        grid = (side, side)
    if grid[0] * grid[1] != n_patch:
        raise ValueError(f"{grid=} holds {grid[0] * grid[1]} patches but the maps have {n_patch}")
    row = r[..., cls_index, num_prefix_tokens:]
    return row.reshape(*row.shape[:-1], *grid)


def upsample_map(heat, size: tuple[int, int]) -> np.ndarray:
    """Bilinearly upsample a [gh, gw] map to ``size`` = (H, W) and rescale it to [0, 1].

    Examples:
        >>> upsample_map(np.array([[0.0, 1.0]]), (2, 4)).shape
        (2, 4)
    """
    h = torch.as_tensor(np.asarray(heat, dtype=np.float32))
    if h.dim() != 2:
        raise ValueError(f"expected a [gh, gw] map; got shape {tuple(h.shape)}")
    up = torch.nn.functional.interpolate(
        h[None, None], size=tuple(size), mode="bilinear", align_corners=False
    )
    up = up[0, 0]
    lo, hi = up.min(), up.max()
    return ((up - lo) / (hi - lo) if hi > lo else torch.zeros_like(up)).numpy()
