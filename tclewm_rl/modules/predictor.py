"""LeWM autoregressive latent predictor with AdaLN-zero action conditioning.

A causal transformer over the last h context latents z_{t-h+1:t}; token t is modulated by the
embedding of its own (frame-skip-stacked) action a_t through AdaLN-zero (DiT, arXiv:2212.09748):
``x += gate · f(LN(x)·(1 + scale) + shift)`` for attention and MLP, with (shift, scale, gate)
regressed from the action embedding by a zero-initialised linear layer, so each block starts as
the identity on its residual stream. A learned positional embedding, a final LayerNorm and the
LeWM projector MLP (with BatchNorm) close it. Output t is the prediction ẑ_{t+1}.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tclewm_rl.modules.encoder import ProjectorMLP
from tclewm_rl.modules.vit import Attention, FeedForward

__all__ = ["ActionConditionedPredictor", "AdaLNZeroBlock", "ARPredictor", "shared_prefix"]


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

    Planning rolls the predictor out one frame at a time; :meth:`modulations` and
    :meth:`predict_next` are its incremental path (eval mode only), equal to the last output of
    :meth:`forward` on the same window to float rounding (tested). A true KV cache does not apply:
    the context slides and the positional embedding is added to the input, so every earlier token's
    keys and values change with its position in each new window. What each step does add is
    computed once instead: the action embedding and the AdaLN modulations of the new action (about
    a third of a naive step's FLOPs, reused by the h windows the action appears in), and only what
    the last output needs from the last block (keys and values of the earlier tokens, the query,
    MLP, final norm and projector of the last one).

    Two more exact savings of :meth:`predict_next`, both about planning's batches: rows that all
    hold the same number of frames n < h (an episode's first plans, the start expanded over every
    candidate) are computed on their last n frames alone, without the padding slots; and leading
    tokens that are the same in every row (the start's context, which every CEM candidate shares at
    the first h − 1 steps of a rollout; :func:`shared_prefix` finds them) are computed once and
    their keys and values broadcast to the rows (``shared``; ``share_prefix = False`` turns it
    off). Causal attention makes both exact: no token reads a later one.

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

    # predict_next takes the window's modulations one per token as well (the latent env's state)
    takes_token_modulations = True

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
        # predict_next(shared=P) computes the leading tokens every row shares once (exact; False: the
        # per-row path, benchmarks/planning.py's same-run baseline). A setting, not a parameter.
        self.share_prefix = True

    def _body(self, z: Tensor, c: Tensor) -> Tensor:
        """Transformer over T <= h tokens: [*, T, D] → [*, T, D] (before the projector)."""
        x = self.emb_drop(z + self.pos_embed[: z.shape[-2]].to(z.dtype))
        for block in self.blocks:
            x = block(x, c)
        return self.norm(x)

    def modulations(self, c: Tensor) -> Tensor:
        """AdaLN modulations of action embeddings: c [*, T, D] → [*, T, depth, 6·D].

        A token's modulation depends on its action only, not on its position or window, so planning
        computes it once per action and keeps it in the context (:meth:`predict_next`).
        """
        return torch.stack([block.modulation(c) for block in self.blocks], dim=-2)

    def predict_next(
        self, z: Tensor, mod: Tensor | Sequence[Tensor], num_valid: Tensor | None = None, *, shared: int = 0
    ) -> Tensor:
        """ẑ for the frame after a window: z [*, T, D], mod [*, T, depth, 6·D] → [*, D] (T <= h).

        Equal to ``forward(z, c)[..., -1, :]`` with ``mod = modulations(c)`` (eval mode). With
        ``num_valid`` [*] or [*, 1] (ints in 1..T) row b holds only its last ``num_valid[b]`` frames:
        the slots before them are padding (any finite values) that no valid token attends to, and
        the valid frames get positions 0..n-1, as in :meth:`forward` on the n frames alone. That
        is how a batch whose rows have different context lengths (episode starts) is stepped;
        where every row holds the same n, the last n frames alone are computed.

        ``mod`` may also be a sequence of the T tokens' modulations, [*, depth, 6·D] each, oldest
        first: the latent planning env keeps its window so, so that sliding it copies nothing
        (``takes_token_modulations``). Compiled (:meth:`compile_planning`), they are stacked inside
        the fused graph; eager, stacked first.

        ``shared`` = P: the caller vouches that the first P of the T tokens (latent and modulation)
        are the same in every row (:func:`shared_prefix` counts them from the latents and the
        actions). They are computed once, as row 0's, and only their keys and values reach the
        other rows' tokens; the result is the same to float rounding (tested). A CEM call saves the
        share of its work that the start's context is (about 11 % of the FLOPs at the ``cpu``
        preset). Ignored where the rows hold different numbers of frames, or with the module's
        ``share_prefix`` set to False.

        Examples:
            >>> pred = ARPredictor(latent_dim=16, num_frames=3, depth=2, heads=2, dim_head=8,
            ...                    mlp_dim=32, proj_hidden=32).eval()
            >>> z, c = torch.randn(5, 3, 16), torch.randn(5, 3, 16)
            >>> torch.allclose(pred.predict_next(z, pred.modulations(c)), pred(z, c)[:, -1], atol=1e-5)
            True
        """
        if self.training:
            raise RuntimeError(
                "ARPredictor.predict_next is the eval-mode (planning) path: in training mode the "
                "projector's BatchNorm would pool statistics over the last tokens only; call .eval()"
            )
        *batch, T, D = z.shape
        depth = len(self.blocks)
        if D != self.latent_dim or not 1 <= T <= self.num_frames:
            raise ValueError(
                f"expected latents [*, T, {self.latent_dim}] with 1 <= T <= h={self.num_frames}, "
                f"got {tuple(z.shape)}"
            )
        mods = None  # the window's modulations token by token, where given so and compiled
        if isinstance(mod, (list, tuple)):
            if len(mod) != T or any(tuple(m.shape) != (*batch, depth, 6 * D) for m in mod):
                raise ValueError(
                    f"expected T={T} modulations [*, depth, 6·D] = {(*batch, depth, 6 * D)}, one per "
                    f"token, got {[tuple(m.shape) for m in mod]}"
                )
            mods = [m.reshape(-1, depth, 6 * D) for m in mod]
            mod = None
            if not self.planning_compiled:  # eager: one window tensor
                mod, mods = torch.stack(mods, dim=1), None
        elif tuple(mod.shape) != (*batch, T, depth, 6 * D):
            raise ValueError(
                f"expected modulations [*, T, depth, 6·D] = {(*batch, T, depth, 6 * D)} (from "
                f"modulations(c)), got {tuple(mod.shape)}"
            )
        else:
            mod = mod.reshape(-1, T, depth, 6 * D)
        z = z.reshape(-1, T, D)  # [B', T, D]
        mask = mask_last = None  # None: every slot is a frame (causal attention, positions 0..T-1)
        if num_valid is not None:
            n = num_valid.reshape(-1, 1).to(device=z.device, dtype=torch.long)  # [B', 1]
            if n.shape[0] != z.shape[0] or bool(((n < 1) | (n > T)).any()):
                raise ValueError(
                    f"num_valid must hold one int in 1..T={T} per row of the batch {tuple(batch)}, got "
                    f"{num_valid.reshape(-1).tolist()[:8]}"
                )
            if bool((n == n[0]).all()):
                # every row holds the same n frames: compute those alone (positions 0..n-1, no padding
                # slots, no mask), as forward on the n frames does
                shared -= T - int(n[0])  # the padding slots dropped from the front
                T = int(n[0])
                z, num_valid = z[:, -T:], None
                mod, mods = (mod[:, -T:], None) if mods is None else (None, mods[-T:])
        P = min(max(int(shared), 0), T - 1) if num_valid is None and self.share_prefix else 0
        if P and z.shape[0] > 1:
            if mods is not None:  # compiled: the window is stacked inside the graph
                out = self._compiled_call("shared_tokens", self._predict_next_shared_tokens, z, P, *mods)
            else:
                out = self._compiled_call("shared", self._predict_next_shared, z, mod, P)  # [B', D]
            return out.reshape(*batch, D)
        if num_valid is None:
            if mods is not None:
                out = self._compiled_call("full_tokens", self._predict_next_full_tokens, z, *mods)
            else:
                out = self._compiled_call("full", self._predict_next_full, z, mod)
            return out.reshape(*batch, D)
        if mods is not None:
            mod = torch.stack(mods, dim=1)
        pos = torch.arange(T, device=z.device) - (T - n)  # [B', T]; < 0: padding
        valid = pos >= 0
        x = z + self.pos_embed[pos.clamp(min=0)].to(z.dtype)
        causal = torch.ones(T, T, dtype=torch.bool, device=z.device).tril()
        eye = torch.eye(T, dtype=torch.bool, device=z.device)
        # a padding slot attends to itself only: its outputs stay finite (0 · NaN would leak)
        mask = ((causal & valid[:, None, :]) | eye)[:, None]  # [B', 1, Tq, Tk]
        mask_last = valid[:, None, None, :]  # [B', 1, 1, Tk]
        return self._next_from(x, mod, mask, mask_last).reshape(*batch, D)

    def _predict_next_full_tokens(self, z: Tensor, *mods: Tensor) -> Tensor:
        return self._predict_next_full(z, torch.stack(mods, dim=1))

    def _predict_next_shared_tokens(self, z: Tensor, P: int, *mods: Tensor) -> Tensor:
        return self._predict_next_shared(z, torch.stack(mods, dim=1), P)

    def _predict_next_full(self, z: Tensor, mod: Tensor) -> Tensor:
        """:meth:`predict_next` of full windows z [B', T, D] (every slot a frame): [B', D]."""
        return self._next_from(z + self.pos_embed[: z.shape[1]].to(z.dtype), mod, None, None)

    def _next_from(self, x: Tensor, mod: Tensor, mask: Tensor | None, mask_last: Tensor | None) -> Tensor:
        """The blocks over x [B', T, D] (positions added), the last block for the last token only;
        ``mask`` None: causal attention over every slot. Returns ẑ [B', D]."""
        depth = len(self.blocks)
        for i, block in enumerate(self.blocks):
            shift1, scale1, gate1, shift2, scale2, gate2 = mod[:, :, i].chunk(6, dim=-1)
            h = block.attn_norm(block.norm1(x) * (1 + scale1) + shift1)  # [B', T, D]
            attn = block.attn
            if i < depth - 1:
                x = x + gate1 * _attend(attn, h, h, mask)
                x = x + gate2 * block.mlp(block.norm2(x) * (1 + scale2) + shift2)
            else:  # last block: keys/values of every token, the rest for the last one only
                x = x[:, -1:] + gate1[:, -1:] * _attend(attn, h[:, -1:], h, mask_last)
                x = x + gate2[:, -1:] * block.mlp(block.norm2(x) * (1 + scale2[:, -1:]) + shift2[:, -1:])
        return self.projector(self.norm(x))[:, -1]  # [B', D]

    def compile_planning(self, enable: bool = True, *, threads: int = 0) -> ARPredictor:
        """Run :meth:`predict_next`'s unmasked paths (full windows, and the shared prefix) through
        ``torch.compile(dynamic=False)``: fewer, fused operations per planning step (outputs equal
        the eager ones to float rounding, tested). Masked batches (rows of different context
        lengths) stay eager. Eval mode only, as :meth:`predict_next` is.

        Each new shape compiles once (seconds; inductor's on-disk cache keeps it across
        processes), so it pays where the same shapes repeat: CEM's candidates. ``threads`` > 0 fixes
        the OpenMP threads of the generated kernels (1 where the caller splits the candidates over
        Python threads, :class:`~tclewm_rl.planning.LatentCEMPlanner`'s ``workers``); 0 uses torch's
        thread count when a shape compiles. ``enable=False`` returns to eager. Needs a C++ compiler
        (inductor's CPU backend); without one the first call says so.
        """
        self._compiled = {} if enable else None
        self._compile_threads = int(threads)
        return self

    @property
    def planning_compiled(self) -> bool:
        """Whether :meth:`compile_planning` is on (the planning path runs compiled)."""
        return getattr(self, "_compiled", None) is not None

    def __getstate__(self):
        # pickling and deepcopy drop the compiled graphs (they hold this instance's bound methods);
        # a copy of a compiled predictor compiles its own on first use
        state = self.__dict__.copy()
        if state.get("_compiled"):
            state["_compiled"] = {}
        return state

    def _compiled_call(self, name: str, fn, *args):
        compiled = getattr(self, "_compiled", None)
        if compiled is None:
            return fn(*args)
        if name not in compiled:
            import torch._dynamo

            # one compiled graph per (shape, prefix length): more than the default 8 in a run that plans
            # with full and short contexts, split and unsplit candidates
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
            options = {"cpp.threads": self._compile_threads} if self._compile_threads > 0 else None
            compiled[name] = torch.compile(fn, dynamic=False, options=options)
        try:
            return compiled[name](*args)
        except (ValueError, TypeError, KeyError):  # the caller's bad input, as in eager mode
            raise
        except Exception as e:  # an inductor failure: no C++ compiler, an unsupported op
            raise RuntimeError(
                f"torch.compile of ARPredictor.predict_next failed ({type(e).__name__}: {str(e)[:300]}); "
                "plan without compiling (compile_planning(False), or leave out --compile-planner)"
            ) from e

    def _predict_next_shared(self, z: Tensor, mod: Tensor, P: int) -> Tensor:
        """:meth:`predict_next` of full windows z [B', T, D] whose first ``P`` tokens (1 <= P < T)
        are the same in every row: those as one row [1, P, D], the other S = T − P tokens per row,
        attending to the prefix's keys and values broadcast to every row. Returns [B', D]."""
        B, T, D = z.shape
        depth = len(self.blocks)
        pos = self.pos_embed[:T].to(z.dtype)
        xp = z[:1, :P] + pos[:P]  # [1, P, D]: the shared prefix, once
        xs = z[:, P:] + pos[P:]  # [B', S, D]
        S = T - P
        # suffix query j (position P + j) sees the whole prefix and suffix tokens 0..j
        mask = torch.ones(S, T, dtype=torch.bool, device=z.device).tril(P)  # [S, T]
        for i, block in enumerate(self.blocks):
            mp, ms = mod[:1, :P, i], mod[:, P:, i]
            shift1p, scale1p, gate1p, shift2p, scale2p, gate2p = mp.chunk(6, dim=-1)
            shift1, scale1, gate1, shift2, scale2, gate2 = ms.chunk(6, dim=-1)
            hp = block.attn_norm(block.norm1(xp) * (1 + scale1p) + shift1p)  # [1, P, D]
            hs = block.attn_norm(block.norm1(xs) * (1 + scale1) + shift1)  # [B', S, D]
            last = i == depth - 1
            qp, kp, vp = _qkv(block.attn, hp, need_q=not last)  # [1, heads, P, dh]
            if last:  # the last block: only the last token's query, MLP and output are needed
                qs, ks, vs = _qkv(block.attn, hs, q_rows=slice(S - 1, S))
                gate1, shift2, scale2, gate2 = (t[:, -1:] for t in (gate1, shift2, scale2, gate2))
                xs, m = xs[:, -1:], None  # the last query sees every key
            else:
                qs, ks, vs = _qkv(block.attn, hs)
                m = mask if S > 1 else None  # one suffix token sees every key
            k = torch.cat([kp.expand(B, -1, -1, -1), ks], dim=2)  # [B', heads, T, dh]
            v = torch.cat([vp.expand(B, -1, -1, -1), vs], dim=2)
            xs = xs + gate1 * _attn_out(block.attn, _sdpa(qs, k, v, m))
            xs = xs + gate2 * block.mlp(block.norm2(xs) * (1 + scale2) + shift2)
            if not last:  # the prefix's own tokens, for the next block's keys and values
                op = _sdpa(qp, kp, vp, causal=P > 1)
                xp = xp + gate1p * _attn_out(block.attn, op)
                xp = xp + gate2p * block.mlp(block.norm2(xp) * (1 + scale2p) + shift2p)
        return self.projector(self.norm(xs))[:, -1]  # [B', D]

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


def shared_prefix(latents: Tensor, actions: Tensor) -> int:
    """How many leading tokens of a batch of windows are the same in every row: latents [*, T, D]
    and the (z-scored) action blocks [*, T, A] whose modulations the tokens carry (the same action
    gives the same modulation). At most T − 1 (the last token's output is what is computed); 0 for
    a single row. What :meth:`ARPredictor.predict_next` takes as ``shared``.

    Planning's rollouts start from one context expanded over every candidate, so at step t the
    first h − 1 − t tokens are the start's own. The actions are compared first (A values per token,
    the fewest), then the latents.

    Examples:
        >>> z, a = torch.randn(1, 3, 4).repeat(5, 1, 1), torch.randn(5, 3, 2)
        >>> a[:, :2] = a[:1, :2]  # the first two actions are every row's
        >>> shared_prefix(z, a)
        2
    """
    z = latents.reshape(-1, *latents.shape[-2:])
    a = actions.reshape(-1, *actions.shape[-2:])
    B, T = z.shape[:2]
    if a.shape[:2] != (B, T):
        raise ValueError(
            f"latents {tuple(latents.shape)} and actions {tuple(actions.shape)} must be [*, T, .]"
        )
    P = 0
    while B > 1 and P < T - 1:
        if not bool((a[:, P] == a[:1, P]).all()) or not bool((z[:, P] == z[:1, P]).all()):
            break
        P += 1
    return P


def _qkv(attn: nn.Module, h: Tensor, *, need_q: bool = True, q_rows: slice | None = None):
    """``attn``'s queries, keys and values of h [B', T, D], each [B', heads, T, dh] (queries of the
    tokens ``q_rows`` only, or None with ``need_q=False``)."""
    B, T, _ = h.shape
    inner = attn.heads * attn.dim_head
    w, b = attn.qkv.weight, attn.qkv.bias  # rows: q, k, v (see Attention.forward)
    if need_q and q_rows is None:  # every token's query: one product
        qkv = F.linear(h, w, b).view(B, T, 3, attn.heads, attn.dim_head).permute(2, 0, 3, 1, 4)
        return qkv.unbind(0)
    q = None
    if need_q:
        hq = h[:, q_rows]
        q = F.linear(hq, w[:inner], None if b is None else b[:inner])
        q = q.view(B, hq.shape[1], attn.heads, attn.dim_head).transpose(1, 2)
    kv = F.linear(h, w[inner:], None if b is None else b[inner:])
    k, v = kv.view(B, T, 2, attn.heads, attn.dim_head).permute(2, 0, 3, 1, 4).unbind(0)
    return q, k, v


def _attn_out(attn: nn.Module, out: Tensor) -> Tensor:
    """Heads [B', heads, Tq, dh] → ``attn``'s output projection [B', Tq, D]."""
    B, _, Tq, _ = out.shape
    return attn.proj_drop(attn.proj(out.transpose(1, 2).reshape(B, Tq, attn.heads * attn.dim_head)))


def _attend(attn: nn.Module, hq: Tensor, hkv: Tensor, mask: Tensor | None) -> Tensor:
    """``attn``'s (causal) attention of the queries of ``hq`` [B', Tq, D] over ``hkv`` [B', T, D]
    (the last Tq tokens of it), with a boolean ``mask`` [B', 1, Tq, T] or ``None`` (causal)."""
    B, T, _ = hkv.shape
    Tq = hq.shape[1]
    inner = attn.heads * attn.dim_head
    w, b = attn.qkv.weight, attn.qkv.bias  # rows: q, k, v (see Attention.forward)
    if Tq == T:
        qkv = F.linear(hkv, w, b).view(B, T, 3, attn.heads, attn.dim_head).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # [B', heads, T, dh]
    else:
        q = F.linear(hq, w[:inner], None if b is None else b[:inner])
        q = q.view(B, Tq, attn.heads, attn.dim_head).transpose(1, 2)  # [B', heads, Tq, dh]
        kv = F.linear(hkv, w[inner:], None if b is None else b[inner:])
        k, v = kv.view(B, T, 2, attn.heads, attn.dim_head).permute(2, 0, 3, 1, 4).unbind(0)
    # mask None: Tq == T is causal, Tq == 1 (the last query) sees every key
    out = _sdpa(q, k, v, mask, causal=mask is None and Tq == T and T > 1)
    out = out.transpose(1, 2).reshape(B, Tq, inner)
    return attn.proj_drop(attn.proj(out))


# key lengths up to this are attended by broadcasting (planning's windows: h = 3), longer ones by
# F.scaled_dot_product_attention
_SHORT_KEYS = 4


def _sdpa(q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None = None, *, causal: bool = False) -> Tensor:
    """``F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=causal)`` (boolean mask,
    True = attend; causal with as many queries as keys): q [B', heads, Tq, dh], k and v
    [B', heads, Tk, dh] → [B', heads, Tq, dh].

    For the few keys of a planning window (Tk <= 4) the scores and the weighted sum are products
    broadcast over [Tq, Tk] and summed, not batched matrix products: at 300 candidates × 4 heads ×
    3 tokens the attention kernel's own cost dominates the tiny arithmetic, and these few
    element-wise operations fuse into one kernel under torch.compile. Equal to the kernel to float
    rounding (tested)."""
    Tq, Tk = q.shape[-2], k.shape[-2]
    if Tk > _SHORT_KEYS:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=causal)
    s = (q.unsqueeze(-2) * k.unsqueeze(-3)).sum(-1) * q.shape[-1] ** -0.5  # [B', heads, Tq, Tk]
    if causal:
        mask = torch.ones(Tq, Tk, dtype=torch.bool, device=q.device).tril()
    if mask is not None:
        s = s.masked_fill(~mask, float("-inf"))
    return (s.softmax(-1).unsqueeze(-1) * v.unsqueeze(-3)).sum(-2)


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

    takes_token_modulations = True  # as ARPredictor.predict_next

    def __init__(self, action_embedder: nn.Module, predictor: ARPredictor) -> None:
        super().__init__()
        self.action_embedder = action_embedder
        self.predictor = predictor

    # The planning interface (tclewm_rl.planning.LatentPlanningEnv steps any module that has it).
    @property
    def history(self) -> int:
        """h, the context frames of a window."""
        return self.predictor.num_frames

    @property
    def latent_dim(self) -> int:
        return self.predictor.latent_dim

    @property
    def action_dim(self) -> int:
        """A = k·7, values of one stacked action block."""
        return self.action_embedder.action_dim

    @property
    def modulation_shape(self) -> tuple[int, int]:
        """Shape of one action's cached modulation: (depth, 6·D)."""
        return (len(self.predictor.blocks), 6 * self.predictor.latent_dim)

    def action_modulations(self, action: Tensor) -> Tensor:
        """Raw stacked actions [*, T, k·7] → AdaLN modulations [*, T, depth, 6·D] (planning)."""
        return self.predictor._compiled_call("modulations", self._action_modulations, action)

    def _action_modulations(self, action: Tensor) -> Tensor:
        return self.predictor.modulations(self.action_embedder(action))

    def compile_planning(self, enable: bool = True, *, threads: int = 0) -> ActionConditionedPredictor:
        """Compile the planning path, :meth:`action_modulations` and :meth:`predict_next`'s
        unmasked paths (:meth:`ARPredictor.compile_planning`)."""
        self.predictor.compile_planning(enable, threads=threads)
        return self

    def predict_next(
        self, latent: Tensor, modulation, num_valid: Tensor | None = None, *, shared: int = 0
    ) -> Tensor:
        """ẑ after a window of latents [*, T, D] with its actions' modulations (a tensor, or one per
        token): see
        :meth:`ARPredictor.predict_next` (``shared``: :func:`shared_prefix`). Equal to
        ``self(latent, action)[..., -1, :]`` in eval mode with ``modulation = action_modulations(action)``."""
        return self.predictor.predict_next(latent, modulation, num_valid, shared=shared)

    def forward(self, latent: Tensor, action: Tensor, *, targets_only: bool = False) -> Tensor:
        if targets_only:
            if latent.dim() < 2 or latent.shape[-2] < 2:
                raise ValueError(
                    f"targets_only needs latents [*, T, D] with T >= 2 frames; got {tuple(latent.shape)}"
                )
            latent, action = latent[..., :-1, :], action[..., :-1, :]  # frames 0 .. T-2
        return self.predictor(latent, self.action_embedder(action))
