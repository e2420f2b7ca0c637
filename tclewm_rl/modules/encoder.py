"""Multi-view ViT encoder of LeWM / TC-LeWM (paper appendix "Model and Implementation Details").

One ViT, shared by all camera views; per view the CLS token h^(k); the CLS tokens concatenated
and mapped by the LeWM projector MLP(in → hidden, BatchNorm, GELU → D) to the latent z_t.
Patch tokens are returned alongside for behaviour cloning (they are not what SIGReg sees).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from tclewm_rl.modules.vit import ViT

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "MultiViewEncoder", "ProjectorMLP"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ProjectorMLP(nn.Module):
    """LeWM projector: ``Linear(in → hidden) → BatchNorm1d → GELU → Linear(hidden → out)``.

    Takes [*, in_dim] with any leading dims: BatchNorm statistics are taken over all leading dims
    together (flattened to one batch, then unflattened), e.g. over B·T rows for a [B, T, in] input.

    Examples:
        >>> proj = ProjectorMLP(8, 32, 4)
        >>> proj(torch.randn(5, 3, 8)).shape
        torch.Size([5, 3, 4])
    """

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.norm = nn.BatchNorm1d(hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, out_dim)

    def forward(self, x: Tensor) -> Tensor:
        *batch, C = x.shape
        h = self.fc1(x.reshape(-1, C))  # [N, hidden]
        h = self.act(self.norm(h))
        return self.fc2(h).view(*batch, -1)


class MultiViewEncoder(nn.Module):
    """Pixels of V views → latent z [*, D], CLS tokens [*, V, C], patch tokens [*, V, P, C].

    Input: either V tensors (one per view, in the order of the config, e.g. agentview then wrist),
    each [*, 3, H, W], or one tensor [*, V, 3, H, W]. ``uint8`` images are scaled to [0, 1];
    floating images are taken as already in [0, 1]. ImageNet mean/std normalisation happens inside
    (buffers, so the statistics travel with the weights). The ViT is shared across views: all
    views go through it as one batch.

    Args:
        vit: the shared backbone.
        num_views: V.
        latent_dim: D.
        proj_hidden: hidden width of the projector MLP (2048 in LeWM).

    Examples:
        >>> enc = MultiViewEncoder(
        ...     ViT(image_size=16, patch_size=8, width=24, depth=1, heads=2), num_views=2, latent_dim=8,
        ...     proj_hidden=32)
        >>> agent = torch.randint(0, 256, (3, 4, 3, 16, 16), dtype=torch.uint8)  # [B, T, 3, H, W]
        >>> wrist = torch.randint(0, 256, (3, 4, 3, 16, 16), dtype=torch.uint8)
        >>> z, cls, patches = enc(agent, wrist)
        >>> z.shape, cls.shape, patches.shape  # [B, T, D], [B, T, V, C], [B, T, V, P, C]
        (torch.Size([3, 4, 8]), torch.Size([3, 4, 2, 24]), torch.Size([3, 4, 2, 4, 24]))
    """

    def __init__(self, vit: ViT, *, num_views: int, latent_dim: int, proj_hidden: int) -> None:
        super().__init__()
        if num_views < 1:
            raise ValueError(f"{num_views=} must be >= 1")
        self.vit = vit
        self.num_views = num_views
        self.latent_dim = latent_dim
        self.projector = ProjectorMLP(num_views * vit.width, proj_hidden, latent_dim)
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(3, 1, 1))
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(3, 1, 1))

    def _stack_views(self, views: tuple[Tensor, ...]) -> Tensor:
        """The accepted input layouts → one tensor [*, V, 3, H, W]."""
        if len(views) == self.num_views:
            shapes = {tuple(v.shape) for v in views}
            if len(shapes) != 1:
                raise ValueError(f"all views must have the same shape, got {sorted(shapes)}")
            return views[0].unsqueeze(-4) if len(views) == 1 else torch.stack(views, dim=-4)
        if len(views) == 1 and views[0].dim() >= 4 and views[0].shape[-4] == self.num_views:
            return views[0]
        raise ValueError(
            f"expected {self.num_views} view tensors [*, 3, H, W] or one tensor "
            f"[*, {self.num_views}, 3, H, W], "
            f"got {len(views)} tensor(s) of shapes {[tuple(v.shape) for v in views]}"
        )

    def normalize(self, pixels: Tensor) -> Tensor:
        """uint8 [*, 3, H, W] (or float in [0, 1]) → ImageNet-normalised float32. Never in place."""
        if pixels.dtype == torch.uint8:
            scale = 1.0 / (255.0 * self.pixel_std)
        elif pixels.is_floating_point():
            scale = 1.0 / self.pixel_std
        else:
            raise TypeError(f"expected uint8 or floating images, got {pixels.dtype}")
        # (x·s - mean) / std in one fused pass over the images: x·(s/std) + (-mean/std)
        return torch.addcmul(-self.pixel_mean / self.pixel_std, pixels.float(), scale)

    def forward(self, *views: Tensor, return_tokens: bool = True) -> Tensor | tuple[Tensor, Tensor, Tensor]:
        """(z [*, D], cls [*, V, C], patch tokens [*, V, P, C]); only z with ``return_tokens=False``."""
        tokens = self.vit(self.normalize(self._stack_views(views)))  # [*, V, 1 + P, C]
        cls = tokens[..., 0, :]  # [*, V, C]
        z = self.projector(cls.flatten(-2))  # [*, V·C] → [*, D]
        if not return_tokens:
            return z
        return z, cls, tokens[..., 1:, :]

    @torch.no_grad()
    def attention_maps(self, *views: Tensor) -> list[Tensor]:
        """Per-block ViT attention probabilities [*, V, heads, N, N] (N = 1 + P), for attention rollout.

        Runs without gradients; rows sum to 1; index 0 along the last two dims is the CLS token.
        """
        _, maps = self.vit(self.normalize(self._stack_views(views)), return_attention=True)
        return maps
