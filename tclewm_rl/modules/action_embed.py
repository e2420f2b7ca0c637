"""LeWM action embedder: frame-skip-stacked actions [*, T, k·7] → per-step embeddings [*, T, D]."""

from __future__ import annotations

from torch import Tensor, nn

__all__ = ["ActionEmbedder"]


class ActionEmbedder(nn.Module):
    """Per-step embedding of the k stacked raw actions between two kept frames.

    LeWM's ``Embedder``: a 1×1 Conv1d over time to ``smoothed_dim`` channels (per step this is a
    Linear, which is how it is written here: same maths, any leading dims), then
    ``Linear(smoothed_dim → mlp_scale·D) → SiLU → Linear(mlp_scale·D → D)``. The actions are
    expected z-scored with dataset statistics (done by the data pipeline, not here).

    Args:
        action_dim: k·7 values per step (28 for frame skip 4).
        embed_dim: D.
        smoothed_dim: channels of the 1×1 convolution (10 in LeWM).
        mlp_scale: hidden width multiplier (4 in LeWM).

    Examples:
        >>> import torch
        >>> emb = ActionEmbedder(action_dim=28, embed_dim=16)
        >>> emb(torch.randn(8, 4, 28)).shape  # [B, T, k·7] → [B, T, D]
        torch.Size([8, 4, 16])
    """

    def __init__(
        self, *, action_dim: int, embed_dim: int, smoothed_dim: int = 10, mlp_scale: int = 4
    ) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.smooth = nn.Linear(action_dim, smoothed_dim)  # == Conv1d(action_dim, smoothed_dim, 1)
        self.mlp = nn.Sequential(
            nn.Linear(smoothed_dim, mlp_scale * embed_dim),
            nn.SiLU(),
            nn.Linear(mlp_scale * embed_dim, embed_dim),
        )

    def forward(self, action: Tensor) -> Tensor:
        if action.shape[-1] != self.action_dim:
            raise ValueError(
                f"expected actions [*, T, {self.action_dim}] (k stacked 7-D actions per step), got "
                f"{tuple(action.shape)}; check the frame skip of the dataset against the model config"
            )
        return self.mlp(self.smooth(action.float()))
