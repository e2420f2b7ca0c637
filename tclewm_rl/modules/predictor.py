"""LeWM autoregressive latent predictor with AdaLN-zero action conditioning.

A causal transformer over the last h context latents z_{t-h+1:t}; token t is modulated by the
embedding of its own (frame-skip-stacked) action a_t through AdaLN-zero (DiT, arXiv:2212.09748):
``x += gate · f(LN(x)·(1 + scale) + shift)`` for attention and MLP, with (shift, scale, gate)
regressed from the action embedding by a zero-initialised linear layer, so each block starts as
the identity on its residual stream. A learned positional embedding, a final LayerNorm and the
LeWM projector MLP (with BatchNorm) close it. Output t is the prediction ẑ_{t+1}.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from tclewm_rl.modules.encoder import ProjectorMLP
from tclewm_rl.modules.vit import Attention, FeedForward

__all__ = ["ActionConditionedPredictor", "AdaLNZeroBlock", "ARPredictor"]


class AdaLNZeroBlock(nn.Module):
    """Causal transformer block modulated per token by a condition c [*, T, dim].

    As in the public LeWM code, attention and MLP keep their own affine pre-LayerNorm after the
    (non-affine) modulated norm.

    Examples:
        >>> block = AdaLNZeroBlock(16, heads=2, dim_head=8, mlp_dim=32)
        >>> x, c = torch.randn(4, 3, 16), torch.randn(4, 3, 16)
        >>> torch.equal(block(x, c), x)  # zero-initialised gates: identity at init
        True
    """

    def __init__(self, dim: int, heads: int, dim_head: int, mlp_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn_norm = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dim_head, dropout=dropout, causal=True, qkv_bias=False)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(nn.LayerNorm(dim), FeedForward(dim, mlp_dim, dropout))
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(c).chunk(6, dim=-1)
        x = x + gate1 * self.attn(self.attn_norm(self.norm1(x) * (1 + scale1) + shift1))
        x = x + gate2 * self.mlp(self.norm2(x) * (1 + scale2) + shift2)
        return x


class ARPredictor(nn.Module):
    """Next-latent predictor: latents z [*, T, D] and action embeddings c [*, T, D] → ẑ [*, T, D].

    Output t predicts z_{t+1} from z_{t-h+1:t} and a_{t-h+1:t}, h = ``num_frames``. For T <= h this
    is one causal pass (the teacher-forced training case: T = h = 3). For T > h each output past
    the first h is taken from a pass over the h frames ending at it (a sliding window, batched), so
    the context never exceeds h and every output keeps the positional embeddings it was trained
    with. In training mode the projector's BatchNorm pools statistics over all leading dims and T
    (as in LeWM); in eval mode outputs are strictly causal.

    Args:
        latent_dim: D (model width; the action embedding must have the same width).
        num_frames: h, the context length (length of the positional embedding).
        depth: number of AdaLN-zero blocks.
        heads, dim_head: attention heads and width per head (LeWM: 16 × 64; may exceed D).
        mlp_dim: feed-forward hidden width.
        proj_hidden: hidden width of the output projector MLP.
        dropout: dropout inside the blocks (LeWM: 0.1).
        emb_dropout: dropout after adding the positional embedding.

    Examples:
        >>> pred = ARPredictor(latent_dim=16, num_frames=3, depth=2, heads=2, dim_head=8, mlp_dim=32,
        ...                    proj_hidden=32)
        >>> z, c = torch.randn(5, 3, 16), torch.randn(5, 3, 16)  # [B, T, D]
        >>> pred(z, c).shape
        torch.Size([5, 3, 16])
        >>> pred(torch.randn(5, 4, 16), torch.randn(5, 4, 16)).shape  # T = 4 > h: sliding window
        torch.Size([5, 4, 16])
    """

    def __init__(
        self,
        *,
        latent_dim: int,
        num_frames: int,
        depth: int,
        heads: int,
        dim_head: int,
        mlp_dim: int,
        proj_hidden: int,
        dropout: float = 0.0,
        emb_dropout: float = 0.0,
    ) -> None:
        super().__init__()
        if num_frames < 1:
            raise ValueError(f"{num_frames=} must be >= 1")
        self.latent_dim = latent_dim
        self.num_frames = num_frames
        # LeWM draws the positional embedding from N(0, 1): the latents it is added to are ~unit scale.
        self.pos_embed = nn.Parameter(torch.randn(num_frames, latent_dim))
        self.emb_drop = nn.Dropout(emb_dropout)
        self.blocks = nn.ModuleList(
            [AdaLNZeroBlock(latent_dim, heads, dim_head, mlp_dim, dropout) for _ in range(depth)]
        )
        self.norm = nn.LayerNorm(latent_dim)
        self.projector = ProjectorMLP(latent_dim, proj_hidden, latent_dim)

    def _body(self, z: Tensor, c: Tensor) -> Tensor:
        """Transformer over T <= h tokens: [*, T, D] → [*, T, D] (before the projector)."""
        x = self.emb_drop(z + self.pos_embed[: z.shape[-2]].to(z.dtype))
        for block in self.blocks:
            x = block(x, c)
        return self.norm(x)

    def forward(self, z: Tensor, c: Tensor) -> Tensor:
        *batch, T, D = z.shape
        if D != self.latent_dim or c.shape != z.shape:
            raise ValueError(
                f"expected latents and action embeddings both [*, T, {self.latent_dim}], got z "
                f"{tuple(z.shape)} and c {tuple(c.shape)}"
            )
        h = self.num_frames
        if T <= h:
            x = self._body(z, c)  # [*, T, D]
        else:
            # windows of h frames ending at t = h-1 .. T-1: [*, T-h+1, h, D]
            zw, cw = (t.unfold(-2, h, 1).transpose(-1, -2) for t in (z, c))
            xw = self._body(zw, cw)
            x = torch.cat([xw[..., 0, :, :], xw[..., 1:, -1, :]], dim=-2)  # [*, T, D]
        return self.projector(x)


class ActionConditionedPredictor(nn.Module):
    """Latents z [*, T, D] and raw stacked actions [*, T, k·7] → ẑ [*, T, D] (embedder + predictor).

    With ``targets_only=True`` it predicts only the T-1 frames that have a target inside the clip,
    from frames 0..T-2 (as the LeWM code does): ẑ [*, T-1, D]. Training uses this: the last
    frame's output has no target, costs a second sliding-window pass for T = h + 1, and in training
    mode would enter the projector's BatchNorm statistics and so change the other outputs.

    Examples:
        >>> from tclewm_rl.modules.action_embed import ActionEmbedder
        >>> net = ActionConditionedPredictor(
        ...     ActionEmbedder(action_dim=28, embed_dim=16),
        ...     ARPredictor(latent_dim=16, num_frames=3, depth=1, heads=2, dim_head=8, mlp_dim=32,
        ...                 proj_hidden=32))
        >>> net(torch.randn(2, 4, 16), torch.randn(2, 4, 28)).shape
        torch.Size([2, 4, 16])
        >>> net(torch.randn(2, 4, 16), torch.randn(2, 4, 28), targets_only=True).shape
        torch.Size([2, 3, 16])
    """

    def __init__(self, action_embedder: nn.Module, predictor: ARPredictor) -> None:
        super().__init__()
        self.action_embedder = action_embedder
        self.predictor = predictor

    def forward(self, latent: Tensor, action: Tensor, *, targets_only: bool = False) -> Tensor:
        if targets_only:
            if latent.dim() < 2 or latent.shape[-2] < 2:
                raise ValueError(
                    f"targets_only needs latents [*, T, D] with T >= 2 frames; got {tuple(latent.shape)}"
                )
            latent, action = latent[..., :-1, :], action[..., :-1, :]  # frames 0 .. T-2
        return self.predictor(latent, self.action_embedder(action))
