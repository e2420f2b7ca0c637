"""A compact Vision Transformer (ViT, arXiv:2010.11929) with obtainable attention maps.

timm is not usable here (it needs torchvision, which does not load with this torch build), so this
is a small, self-contained ViT: patch embedding, a CLS token, a learned positional embedding and
pre-norm transformer blocks, closed by a final LayerNorm (as in HF ``ViTModel.last_hidden_state``,
which the public LeWM code reads its CLS token from).

The default path uses ``F.scaled_dot_product_attention``; ``return_attention=True`` takes an
explicit softmax path that also returns every block's attention probabilities (for attention
rollout, arXiv:2005.00928) and gives the same tokens up to float rounding.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["Attention", "FeedForward", "ViT", "ViTBlock"]


def _dropout(p: float) -> nn.Module:
    # nn.Dropout(0.0) still copies its input in training mode; at p = 0 skip it.
    return nn.Dropout(p) if p > 0 else nn.Identity()


class Attention(nn.Module):
    """Multi-head self-attention over tokens [*, N, C] (any leading dims).

    Args:
        dim: token width C.
        heads: number of heads.
        dim_head: width per head; ``None`` gives ``dim // heads``.
        dropout: dropout on the attention probabilities and on the output projection (training only).
        causal: mask future tokens (token i attends to tokens <= i).

    Examples:
        >>> attn = Attention(32, heads=4)
        >>> x = torch.randn(2, 5, 7, 32)
        >>> attn(x).shape
        torch.Size([2, 5, 7, 32])
        >>> y, probs = attn(x, return_attention=True)
        >>> probs.shape  # [*, heads, N, N]
        torch.Size([2, 5, 4, 7, 7])
    """

    def __init__(
        self,
        dim: int,
        heads: int,
        dim_head: int | None = None,
        *,
        dropout: float = 0.0,
        causal: bool = False,
        qkv_bias: bool = True,
    ) -> None:
        super().__init__()
        if dim_head is None:
            if dim % heads:
                raise ValueError(f"{dim=} must be divisible by {heads=} (or pass dim_head explicitly)")
            dim_head = dim // heads
        self.heads = heads
        self.dim_head = dim_head
        self.dropout = dropout
        self.causal = causal
        inner = heads * dim_head
        self.qkv = nn.Linear(dim, 3 * inner, bias=qkv_bias)
        self.proj = nn.Linear(inner, dim)
        self.proj_drop = _dropout(dropout)

    def forward(self, x: Tensor, return_attention: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        *batch, N, _ = x.shape
        x = x.reshape(-1, N, x.shape[-1])  # [B', N, C]
        # contiguous q, k, v: the bmm on permuted views was ~30 % slower (bf16, this 2-core AMX CPU)
        qkv = self.qkv(x).view(x.shape[0], N, 3, self.heads, self.dim_head).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.contiguous().unbind(0)  # [B', h, N, dh] each
        drop = self.dropout if self.training else 0.0
        if return_attention or (q.device.type == "cpu" and q.dtype == torch.bfloat16):
            # Explicit path. Besides giving the maps, it is the fast one for bf16 on CPU: there the
            # fused SDPA kernels ran forward+backward ~6x slower than these two AMX bf16 matmuls
            # (torch 2.13, 256 x 4 heads x 65 tokens; see benchmarks/model_flops.py).
            scores = (q * self.dim_head**-0.5) @ k.transpose(-2, -1)  # [B', h, N, N]
            if self.causal:
                mask = torch.ones(N, N, dtype=torch.bool, device=x.device).triu(1)
                scores = scores.masked_fill(mask, float("-inf"))
            # Maps are returned in fp32 (rows sum to 1 to fp32 precision); training keeps q's dtype.
            probs = scores.float().softmax(dim=-1) if return_attention else scores.softmax(dim=-1)
            out = F.dropout(probs, drop, self.training).to(v.dtype) @ v
        else:
            out = F.scaled_dot_product_attention(q, k, v, dropout_p=drop, is_causal=self.causal)
        out = out.transpose(1, 2).reshape(*batch, N, self.heads * self.dim_head)
        out = self.proj_drop(self.proj(out))
        if return_attention:
            return out, probs.view(*batch, self.heads, N, N)
        return out


class FeedForward(nn.Sequential):
    """Two-layer GELU MLP ``dim -> hidden -> dim`` with dropout (transformer feed-forward)."""

    def __init__(self, dim: int, hidden: int, dropout: float = 0.0) -> None:
        super().__init__(
            nn.Linear(dim, hidden),
            nn.GELU(),
            _dropout(dropout),
            nn.Linear(hidden, dim),
            _dropout(dropout),
        )


class ViTBlock(nn.Module):
    """Pre-norm transformer block: ``x + attn(LN(x))``, then ``x + mlp(LN(x))``."""

    def __init__(self, dim: int, heads: int, mlp_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads, dropout=dropout)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = FeedForward(dim, mlp_dim, dropout)

    def forward(self, x: Tensor, return_attention: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        if return_attention:
            a, probs = self.attn(self.norm1(x), return_attention=True)
        else:
            a = self.attn(self.norm1(x))
        x = x + a
        x = x + self.mlp(self.norm2(x))
        return (x, probs) if return_attention else x


class ViT(nn.Module):
    """Vision Transformer on float images [*, C, H, W] → tokens [*, 1 + P, width] (CLS first).

    The images are expected already normalised (see :class:`~tclewm_rl.modules.MultiViewEncoder`,
    which does the ImageNet normalisation). Output tokens pass through a final LayerNorm.

    Args:
        image_size: H = W of the input.
        patch_size: side of a square patch; must divide ``image_size``. P = (image_size/patch_size)².
        width: token width C.
        depth: number of blocks.
        heads: attention heads per block (``width`` must be divisible by it).
        mlp_ratio: feed-forward hidden width is ``mlp_ratio * width``.
        in_chans: input channels.
        dropout: dropout inside the blocks.

    Examples:
        >>> vit = ViT(image_size=32, patch_size=8, width=48, depth=2, heads=3)
        >>> vit(torch.randn(2, 3, 3, 32, 32)).shape  # 1 CLS + 16 patches
        torch.Size([2, 3, 17, 48])
        >>> tokens, maps = vit(torch.randn(4, 3, 32, 32), return_attention=True)
        >>> len(maps), maps[0].shape  # one [*, heads, N, N] map per block
        (2, torch.Size([4, 3, 17, 17]))
    """

    def __init__(
        self,
        *,
        image_size: int,
        patch_size: int,
        width: int,
        depth: int,
        heads: int,
        mlp_ratio: float = 4.0,
        in_chans: int = 3,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if image_size % patch_size:
            raise ValueError(
                f"{image_size=} is not divisible by {patch_size=}; choose a patch size that divides it"
            )
        if width % heads:
            raise ValueError(f"{width=} must be divisible by {heads=}")
        self.image_size = image_size
        self.patch_size = patch_size
        self.in_chans = in_chans
        self.width = width
        self.grid = image_size // patch_size
        self.num_patches = self.grid**2
        # A linear map of flattened patches == Conv2d(kernel=stride=patch); the reshape + Linear
        # form is as fast on CPU and runs under autocast on any device.
        self.patch_embed = nn.Linear(in_chans * patch_size**2, width)
        self.cls_token = nn.Parameter(torch.zeros(1, width))
        self.pos_embed = nn.Parameter(torch.zeros(1 + self.num_patches, width))
        self.blocks = nn.ModuleList(
            [ViTBlock(width, heads, int(mlp_ratio * width), dropout) for _ in range(depth)]
        )
        self.norm = nn.LayerNorm(width, eps=1e-6)
        self._init_weights()

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def patchify(self, x: Tensor) -> Tensor:
        """[*, C, H, W] → flattened patches [B', P, C·p·p] (row-major patch order, leading dims merged)."""
        *batch, C, H, W = x.shape
        if (C, H, W) != (self.in_chans, self.image_size, self.image_size):
            raise ValueError(
                f"expected images [*, {self.in_chans}, {self.image_size}, {self.image_size}], got "
                f"{tuple(x.shape)}; resize the images or build the ViT with image_size={H}"
            )
        p, g = self.patch_size, self.grid
        x = x.reshape(-1, C, g, p, g, p).permute(0, 2, 4, 1, 3, 5)  # [B', g, g, C, p, p]
        return x.reshape(x.shape[0], g * g, C * p * p)

    def forward(self, x: Tensor, return_attention: bool = False) -> Tensor | tuple[Tensor, list[Tensor]]:
        """Tokens [*, 1 + P, width]; with ``return_attention`` also the per-block maps [*, heads, N, N]."""
        batch = x.shape[:-3]
        tokens = self.patch_embed(self.patchify(x))  # [B', P, C]
        cls = self.cls_token.to(tokens.dtype).expand(tokens.shape[0], 1, -1)
        tokens = torch.cat([cls, tokens], dim=1) + self.pos_embed.to(tokens.dtype)  # [B', N, C]
        maps = []
        for block in self.blocks:
            if return_attention:
                tokens, probs = block(tokens, return_attention=True)
                maps.append(probs.view(*batch, *probs.shape[1:]))
            else:
                tokens = block(tokens)
        tokens = self.norm(tokens)
        tokens = tokens.view(*batch, *tokens.shape[1:])
        return (tokens, maps) if return_attention else tokens
