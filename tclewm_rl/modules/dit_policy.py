"""DiT-style flow-matching action head and the visual tokens it reads.

The behaviour-cloning policy of the paper (appendix "Behavior-cloning head") conditions on 34 visual
tokens from the frozen world-model encoder: per camera view the CLS token plus a 4×4 spatially
pooled grid of patch tokens. A DiT-style head (Peebles & Xie, arXiv:2212.09748) turns H = 8 noisy
action tokens into a flow-matching velocity: the action tokens self-attend, cross-attend to the
visual tokens, and every block is modulated by the flow time γ and the task id through AdaLN-zero.

Everything here is a plain ``nn.Module`` / function: tensors in, tensors out, any leading dims.
``TensorDict`` wiring lives in :mod:`tclewm_rl.modules.policy`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from tclewm_rl import keys

__all__ = [
    "visual_tokens",
    "VisualTokenPooler",
    "DiTHeadConfig",
    "DiTHead",
    "DiTBlock",
    "timestep_embedding",
]


# ----------------------------------------------------------------------------------------------
# Visual tokens
# ----------------------------------------------------------------------------------------------
def visual_tokens(patch_tokens: torch.Tensor, cls_tokens: torch.Tensor, *, grid: int = 4) -> torch.Tensor:
    """Per view the CLS token followed by a ``grid × grid`` adaptive-average-pooled patch grid.

    Args:
        patch_tokens: ``[*, V, P, C]`` patch tokens (CLS excluded), ``P = g·g`` in row-major order
            (the ViT convention: patch ``(row, col)`` at index ``row·g + col``), ``g >= grid``.
        cls_tokens: ``[*, V, C]``.
        grid: side of the pooled grid (4 in the paper).

    Returns:
        ``[*, V·(1 + grid²), C]``; view-major: ``[cls_0, pool_0(0,0), ..., pool_0(3,3), cls_1, ...]``.
        For 2 views and ``grid=4`` that is the paper's 34 tokens.

    Examples:
        >>> patch, cls = torch.randn(2, 5, 2, 64, 32), torch.randn(2, 5, 2, 32)  # [B, T, V, P, C]
        >>> visual_tokens(patch, cls).shape
        torch.Size([2, 5, 34, 32])
    """
    if grid < 1:
        raise ValueError(f"{grid=} must be >= 1")
    if patch_tokens.ndim < 3:
        raise ValueError(f"patch_tokens must be [*, V, P, C], got shape {tuple(patch_tokens.shape)}")
    *batch, V, P, C = patch_tokens.shape
    if tuple(cls_tokens.shape) != (*batch, V, C):
        raise ValueError(
            f"cls_tokens must be [*, V, C] = {(*batch, V, C)} to match patch_tokens "
            f"{tuple(patch_tokens.shape)}, got {tuple(cls_tokens.shape)}"
        )
    g = math.isqrt(P)
    if g * g != P:
        raise ValueError(
            f"patch_tokens has P={P} patches, which is not a square grid; pass patch tokens only "
            "(drop the CLS / register tokens) from a square image"
        )
    if g < grid:
        raise ValueError(
            f"patch grid {g}x{g} is smaller than the pooled grid {grid}x{grid}; use a larger image or "
            f"a smaller patch size (need g >= {grid}), or pass grid <= {g}"
        )
    # [*, V, P, C] -> [N, C, g, g] -> pool -> [N, C, grid, grid] -> [*, V, grid², C]
    x = patch_tokens.reshape(-1, g, g, C).permute(0, 3, 1, 2)
    x = F.adaptive_avg_pool2d(x, grid)
    x = x.flatten(2).transpose(1, 2).reshape(*batch, V, grid * grid, C)
    out = torch.cat([cls_tokens.unsqueeze(-2), x], dim=-2)  # [*, V, 1 + grid², C]
    return out.reshape(*batch, V * (1 + grid * grid), C)


class VisualTokenPooler(nn.Module):
    """:func:`visual_tokens` as a module (no parameters), for ``TensorDictModule`` wiring.

    Examples:
        >>> from tensordict.nn import TensorDictModule
        >>> from tensordict import TensorDict
        >>> from tclewm_rl import keys
        >>> in_keys = [keys.PATCH_TOKENS, keys.CLS_TOKENS]
        >>> pool = TensorDictModule(VisualTokenPooler(), in_keys, ["visual_tokens"])
        >>> td = TensorDict(
        ...     {keys.PATCH_TOKENS: torch.randn(3, 2, 16, 8), keys.CLS_TOKENS: torch.randn(3, 2, 8)}, [3]
        ... )
        >>> pool(td)["visual_tokens"].shape
        torch.Size([3, 34, 8])
    """

    def __init__(self, grid: int = 4):
        super().__init__()
        if grid < 1:
            raise ValueError(f"{grid=} must be >= 1")
        self.grid = grid

    def forward(self, patch_tokens: torch.Tensor, cls_tokens: torch.Tensor) -> torch.Tensor:
        return visual_tokens(patch_tokens, cls_tokens, grid=self.grid)

    def extra_repr(self) -> str:
        return f"grid={self.grid}"


# ----------------------------------------------------------------------------------------------
# DiT head
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class DiTHeadConfig:
    """Sizes of the DiT flow-matching head.

    Presets: :meth:`preset` ``"cpu"`` (small, fast on a laptop CPU) and ``"paper"``. The paper does
    not give the head's width/depth; ``"paper"`` uses DiT-S width and heads (384, 6; Peebles & Xie)
    at depth 6, a usual size for BC action heads.
    """

    token_dim: int = dataclasses.field(
        default=192, metadata={"help": "width C of the visual tokens (the encoder's width)"}
    )
    num_tasks: int = dataclasses.field(default=10, metadata={"help": "size of the task-id embedding"})
    action_dim: int = dataclasses.field(default=keys.ACTION_DIM, metadata={"help": "action size"})
    horizon: int = dataclasses.field(default=keys.ACTION_CHUNK_LEN, metadata={"help": "chunk length H"})
    num_visual_tokens: int = dataclasses.field(
        default=34, metadata={"help": "number of visual tokens (learned position embedding per token)"}
    )
    width: int = dataclasses.field(default=128, metadata={"help": "transformer width"})
    depth: int = dataclasses.field(default=3, metadata={"help": "number of DiT blocks"})
    heads: int = dataclasses.field(default=4, metadata={"help": "attention heads"})
    mlp_ratio: float = dataclasses.field(default=4.0, metadata={"help": "MLP hidden = mlp_ratio·width"})
    dropout: float = dataclasses.field(default=0.0, metadata={"help": "attention/MLP dropout"})
    time_freq_dim: int = dataclasses.field(default=128, metadata={"help": "sinusoidal size for γ"})
    task_id_offset: int = dataclasses.field(
        default=0,
        metadata={
            "help": "added to every task id before the task embedding: a head that numbers the tasks of "
            "several suites as one (the all-suites comparison) reads each suite's own task ids"
        },
    )

    def __post_init__(self):
        for name in ("token_dim", "num_tasks", "action_dim", "horizon", "num_visual_tokens", "width"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.depth < 1:
            raise ValueError(f"depth={self.depth} must be >= 1")
        if self.task_id_offset < 0:
            raise ValueError(f"task_id_offset={self.task_id_offset} must be >= 0")
        if self.heads < 1 or self.width % self.heads:
            raise ValueError(f"width={self.width} must be a positive multiple of heads={self.heads}")
        if self.mlp_ratio <= 0:
            raise ValueError(f"mlp_ratio={self.mlp_ratio} must be > 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout={self.dropout} must be in [0, 1)")
        if self.time_freq_dim < 2 or self.time_freq_dim % 2:
            raise ValueError(f"time_freq_dim={self.time_freq_dim} must be an even number >= 2")

    @classmethod
    def preset(cls, name: Literal["cpu", "paper"], **overrides) -> DiTHeadConfig:
        """``"cpu"``: width 128, depth 3, 4 heads (1.3 M parameters at token_dim 192; ≤ 20 ms per
        10-step chunk at batch 1 on one CPU core). ``"paper"``: width 384, depth 6, 6 heads (23 M).

        Examples:
            >>> DiTHeadConfig.preset("cpu", token_dim=64, num_tasks=10).width
            128
        """
        presets = {
            "cpu": dict(width=128, depth=3, heads=4, mlp_ratio=4.0),
            "paper": dict(width=384, depth=6, heads=6, mlp_ratio=4.0),
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; use one of {sorted(presets)}")
        return cls(**{**presets[name], **overrides})


def timestep_embedding(t: torch.Tensor, dim: int, *, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding ``[*] -> [*, dim]`` (DiT / ADM). Flow time γ ∈ [0, 1] is scaled by 1000
    by the caller so that the frequencies cover it as they cover DDPM step indices.

    Examples:
        >>> timestep_embedding(torch.zeros(2, 3), 8).shape
        torch.Size([2, 3, 8])
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float().unsqueeze(-1) * freqs  # [*, half]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def _scale_offset(width: int, n_chunks: int, scale_slots: tuple[int, ...]) -> torch.Tensor:
    """[n_chunks·width] with ones in the ``scale`` chunks: ``adaLN(c) + offset`` holds ``1 + scale``,
    so that modulation is one fused ``addcmul`` (per-op overhead dominates at batch 1)."""
    off = torch.zeros(n_chunks, width)
    off[list(scale_slots)] = 1.0
    return off.flatten()


class _Attention(nn.Module):
    """Multi-head attention on ``[N, L, W]`` with SDPA; keys/values may come pre-projected."""

    def __init__(self, width: int, heads: int, dropout: float, *, cross: bool):
        super().__init__()
        self.heads = heads
        self.cross = cross
        self.dropout = dropout
        if cross:
            self.q = nn.Linear(width, width)
            self.kv = nn.Linear(width, 2 * width)
        else:
            self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        N, L, W = x.shape
        return x.view(N, L, self.heads, W // self.heads).transpose(1, 2)  # [N, heads, L, W/heads]

    def project_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Cross-attention keys/values of ``memory`` [N, M, W]; independent of x and γ, so the
        Euler sampler computes them once per chunk."""
        k, v = self.kv(memory).chunk(2, dim=-1)
        return self._split(k), self._split(v)

    def forward(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        N, L, W = x.shape
        if self.cross:
            q = self._split(self.q(x))
            k, v = kv
        else:
            q, k, v = (self._split(t) for t in self.qkv(x).chunk(3, dim=-1))
        p = self.dropout if self.training else 0.0
        if q.device.type == "cpu" and q.dtype == torch.bfloat16:
            # Explicit attention on CPU under bf16: SDPA's CPU bf16 backward ran ~13x slower than
            # fp32 here (torch 2.13, B = 256), and SDPA in fp32 paid bf16 -> fp32 copies of k, v and
            # zero-filled gradient buffers (~15 % of a BC step); over these few tokens (8 queries,
            # 8 or 34 keys) two bf16 matmuls with the softmax in fp32 were faster than both.
            scores = (q * q.shape[-1] ** -0.5) @ k.transpose(-2, -1)  # [N, heads, L, M]
            probs = F.dropout(scores.float().softmax(dim=-1), p, self.training).to(v.dtype)
            out = probs @ v
        else:
            out = F.scaled_dot_product_attention(q, k, v, dropout_p=p)  # [N, heads, L, W/heads]
        return self.proj(out.transpose(1, 2).reshape(N, L, W))


class DiTBlock(nn.Module):
    """Self-attention, cross-attention and MLP, each pre-norm, AdaLN-zero modulated by the
    conditioning vector ``c`` (shift, scale, gate per sub-layer; the modulation is zero-initialised
    so each block starts as the identity)."""

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.self_attn = _Attention(width, heads, dropout, cross=False)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.cross_attn = _Attention(width, heads, dropout, cross=True)
        self.norm3 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(width, hidden),
            nn.GELU(approximate="tanh"),
            nn.Dropout(dropout) if dropout > 0 else nn.Identity(),  # per-op overhead counts at batch 1
            nn.Linear(hidden, width),
        )
        self.adaLN = nn.Sequential(nn.SiLU(), nn.Linear(width, 9 * width))
        nn.init.zeros_(self.adaLN[-1].weight)
        nn.init.zeros_(self.adaLN[-1].bias)
        self.register_buffer("scale_offset", _scale_offset(width, 9, (1, 4, 7)), persistent=False)

    def modulation(self, c: torch.Tensor) -> torch.Tensor:
        """Conditioning c [..., N, W] → modulation [..., N, 1, 9W]: (shift, 1 + scale, gate) for
        self-attention, cross-attention and MLP."""
        return (self.adaLN(c) + self.scale_offset).unsqueeze(-2)

    def forward(
        self, x: torch.Tensor, mod: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor]
    ) -> torch.Tensor:
        # x: [N, H, W] action tokens; mod: [N, 1, 9W] = self.modulation(c) for the conditioning c;
        # kv: pre-projected cross-attention keys/values. The modulation is an argument so that the
        # Euler sampler can compute it for all its flow times in one batched call.
        sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = mod.chunk(9, dim=-1)  # each [N, 1, W]
        x = torch.addcmul(x, g1, self.self_attn(torch.addcmul(sh1, self.norm1(x), sc1)))
        x = torch.addcmul(x, g2, self.cross_attn(torch.addcmul(sh2, self.norm2(x), sc2), kv))
        x = torch.addcmul(x, g3, self.mlp(torch.addcmul(sh3, self.norm3(x), sc3)))
        return x


class DiTHead(nn.Module):
    """Flow-matching velocity field ``v(X_γ, γ, V, i)`` over an action chunk.

    Args:
        cfg: sizes (:class:`DiTHeadConfig`).

    Forward:
        ``noisy_actions`` [*, H, A], ``gamma`` [*] (flow time in [0, 1]), ``tokens`` [*, N, C]
        (N = ``cfg.num_visual_tokens`` visual tokens of width C = ``cfg.token_dim``), ``task_id``
        [*] int64 → velocity [*, H, A].

    For repeated calls with the same conditioning (the Euler loop), use
    :meth:`prepare` once and :meth:`velocity` per step; ``forward`` is exactly the two combined.

    Examples:
        >>> head = DiTHead(DiTHeadConfig(token_dim=16, num_tasks=3, width=32, depth=1, heads=2))
        >>> x, g = torch.randn(4, 8, 7), torch.rand(4)
        >>> v = head(x, g, torch.randn(4, 34, 16), torch.tensor([0, 1, 2, 0]))
        >>> v.shape
        torch.Size([4, 8, 7])
    """

    def __init__(self, cfg: DiTHeadConfig):
        super().__init__()
        self.cfg = cfg
        W = cfg.width
        self.action_in = nn.Linear(cfg.action_dim, W)
        self.action_pos = nn.Parameter(torch.zeros(cfg.horizon, W))
        self.token_in = nn.Linear(cfg.token_dim, W)
        self.token_pos = nn.Parameter(torch.zeros(cfg.num_visual_tokens, W))
        self.token_norm = nn.LayerNorm(W)
        self.time_mlp = nn.Sequential(nn.Linear(cfg.time_freq_dim, W), nn.SiLU(), nn.Linear(W, W))
        self.task_emb = nn.Embedding(cfg.num_tasks, W)
        self.blocks = nn.ModuleList(
            DiTBlock(W, cfg.heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.depth)
        )
        self.final_norm = nn.LayerNorm(W, elementwise_affine=False, eps=1e-6)
        self.final_adaLN = nn.Sequential(nn.SiLU(), nn.Linear(W, 2 * W))
        self.register_buffer("final_scale_offset", _scale_offset(W, 2, (1,)), persistent=False)
        self.action_out = nn.Linear(W, cfg.action_dim)
        self._init_weights()

    def _init_weights(self):
        # DiT initialisation: xavier linears, small position/task embeddings, zero AdaLN and output.
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.action_pos, std=0.02)
        nn.init.normal_(self.token_pos, std=0.02)
        nn.init.normal_(self.task_emb.weight, std=0.02)
        for m in self.time_mlp:
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
        for blk in self.blocks:
            nn.init.zeros_(blk.adaLN[-1].weight)
            nn.init.zeros_(blk.adaLN[-1].bias)
        nn.init.zeros_(self.final_adaLN[-1].weight)
        nn.init.zeros_(self.final_adaLN[-1].bias)
        nn.init.zeros_(self.action_out.weight)
        nn.init.zeros_(self.action_out.bias)

    def _check(self, tokens: torch.Tensor, task_id: torch.Tensor) -> None:
        cfg = self.cfg
        if tokens.ndim < 2 or tokens.shape[-2:] != (cfg.num_visual_tokens, cfg.token_dim):
            raise ValueError(
                f"tokens must be [*, {cfg.num_visual_tokens}, {cfg.token_dim}] (num_visual_tokens, "
                f"token_dim of the head config), got {tuple(tokens.shape)}; rebuild the head with the "
                "encoder's token count/width"
            )
        if task_id.shape != tokens.shape[:-2]:
            raise ValueError(
                f"task_id must have the batch shape of tokens {tuple(tokens.shape[:-2])}, got "
                f"{tuple(task_id.shape)} (squeeze a trailing [1] dim)"
            )
        if task_id.dtype.is_floating_point:
            raise TypeError(f"task_id must be an integer tensor, got {task_id.dtype}")
        if task_id.numel() and (int(task_id.min()) < 0 or int(task_id.max()) >= cfg.num_tasks):
            raise ValueError(
                f"task_id values must be in [0, {cfg.num_tasks}) (num_tasks of the head config), got "
                f"min {int(task_id.min())}, max {int(task_id.max())}; is this policy from another suite?"
            )

    def _modulations(
        self, gamma: torch.Tensor, task: torch.Tensor
    ) -> tuple[list[torch.Tensor], torch.Tensor]:
        """AdaLN modulations for flow times ``gamma`` [..., N] and task embeddings ``task`` [N, W]:
        per block [..., N, 1, 9W], and the final layer's [..., N, 1, 2W]."""
        c = self.time_mlp(timestep_embedding(1000.0 * gamma, self.cfg.time_freq_dim).to(task.dtype)) + task
        final = (self.final_adaLN(c) + self.final_scale_offset).unsqueeze(-2)  # [..., N, 1, 2W]
        return [blk.modulation(c) for blk in self.blocks], final

    def prepare(
        self, tokens: torch.Tensor, task_id: torch.Tensor, *, gammas: torch.Tensor | None = None
    ) -> dict:
        """Everything that does not depend on X_γ: per-block cross-attention keys/values and the
        task embedding; with ``gammas`` (1-D: the flow times a sampler will query, e.g. its Euler
        grid) also the AdaLN modulations of those times, computed in one batched call.
        ``tokens`` [*, N, C], ``task_id`` [*]."""
        if self.cfg.task_id_offset:
            task_id = task_id + self.cfg.task_id_offset  # the numbering the embedding was trained in
        self._check(tokens, task_id)
        batch = tokens.shape[:-2]
        mem = self.token_norm(
            self.token_in(tokens.reshape(-1, *tokens.shape[-2:])) + self.token_pos
        )  # [N, M, W]
        kvs = [blk.cross_attn.project_kv(mem) for blk in self.blocks]
        task = self.task_emb(task_id.reshape(-1))  # [N, W]
        ctx = {"batch": batch, "kv": kvs, "task": task, "steps": {}}
        if gammas is not None:
            if gammas.ndim != 1:
                raise ValueError(f"gammas must be 1-D flow times, got shape {tuple(gammas.shape)}")
            g = gammas.to(task.device).reshape(-1, 1).expand(-1, task.shape[0])  # [S, N]
            mods, final = self._modulations(g, task)
            for i, key in enumerate(gammas.tolist()):
                ctx["steps"][key] = ([m[i] for m in mods], final[i])
        return ctx

    def velocity(self, noisy_actions: torch.Tensor, gamma: torch.Tensor, ctx: dict) -> torch.Tensor:
        """Velocity for ``noisy_actions`` [*, H, A] at flow time ``gamma`` ([*] or a scalar) under a
        conditioning ``ctx`` from :meth:`prepare` (scalar times given to ``prepare`` are looked up)."""
        cfg = self.cfg
        batch = ctx["batch"]
        if tuple(noisy_actions.shape) != (*batch, cfg.horizon, cfg.action_dim):
            raise ValueError(
                f"noisy_actions must be {(*batch, cfg.horizon, cfg.action_dim)} ([*, H, A] with the tokens' "
                f"batch shape), got {tuple(noisy_actions.shape)}"
            )
        gamma = torch.as_tensor(gamma, device=noisy_actions.device)
        cached = ctx["steps"].get(gamma.item()) if gamma.ndim == 0 and ctx["steps"] else None
        if cached is not None:
            mods, final = cached
        else:
            mods, final = self._modulations(gamma.expand(batch).reshape(-1), ctx["task"])  # [N, ·]
        x = (
            self.action_in(noisy_actions.reshape(-1, cfg.horizon, cfg.action_dim)) + self.action_pos
        )  # [N, H, W]
        for blk, mod, kv in zip(self.blocks, mods, ctx["kv"]):
            x = blk(x, mod, kv)
        shift, scale = final.chunk(2, dim=-1)
        v = self.action_out(torch.addcmul(shift, self.final_norm(x), scale))  # [N, H, A]
        return v.reshape(*batch, cfg.horizon, cfg.action_dim)

    def forward(
        self, noisy_actions: torch.Tensor, gamma: torch.Tensor, tokens: torch.Tensor, task_id: torch.Tensor
    ) -> torch.Tensor:
        return self.velocity(noisy_actions, gamma, self.prepare(tokens, task_id))
