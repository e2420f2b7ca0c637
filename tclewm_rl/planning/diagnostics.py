"""Open-loop diagnostics of a world model: its k-step latent prediction on held-out episodes.

For every held-out episode and every frame-skip offset s, the kept frames are s, s + f, s + 2f, …
(f = the model's frame skip) with the f raw actions between two kept frames stacked into a block,
as in training. From each context of h latents and their h − 1 blocks the predictor is rolled out
open loop with the episode's own next blocks, and ẑ_{i+k} is compared with z_{i+k} for
k = 1 … K. R²_k = 1 − Σ‖ẑ − z‖² / Σ‖z − z̄‖², against the latent's own variance over the same
targets (z̄ their mean), so that models with different latent scales (Raw and TC) compare. Next to it
the copy-the-last-latent baseline (ẑ_{i+k} = z_i), which any useful predictor should beat.
"""

from __future__ import annotations

from typing import Any

import torch

from tclewm_rl import keys

__all__ = ["open_loop_r2", "rollout_latents"]


@torch.no_grad()
def rollout_latents(
    predictor, context: torch.Tensor, blocks: torch.Tensor, future: torch.Tensor
) -> torch.Tensor:
    """Open-loop rollout with the incremental path: context latents [M, h, D], the h − 1 blocks
    between them [M, h − 1, A] (z-scored), the next K blocks [M, K, A] → ẑ [M, K, D]."""
    h = predictor.history
    mod_ctx = predictor.action_modulations(blocks)  # [M, h-1, ...]
    mod_new = predictor.action_modulations(future)  # [M, K, ...]
    z, m, out = context, mod_ctx, []
    for t in range(future.shape[1]):
        m = torch.cat([m, mod_new[:, t : t + 1]], 1)[:, -h:]
        nxt = predictor.predict_next(z, m)
        out.append(nxt)
        z = torch.cat([z, nxt[:, None]], 1)[:, -h:]
        m = m[:, 1:] if m.shape[1] == h else m
    return torch.stack(out, 1)


@torch.no_grad()
def open_loop_r2(
    world_model,
    dataset,
    *,
    max_k: int = 5,
    split: str = "val",
    max_episodes: int | None = None,
    batch_size: int = 256,
) -> dict[str, Any]:
    """k-step open-loop R² of a loaded world model on ``dataset``'s ``split`` episodes (k = 1..max_k).

    Returns ``{"k", "r2", "r2_copy", "mse", "latent_var", "windows", "episodes"}`` (lists over k).
    """
    if max_k < 1:
        raise ValueError(f"{max_k=} must be >= 1")
    enc = world_model["encoder"]
    norm = world_model["action_norm"].module
    pred = world_model["predictor"].module.eval()
    A = int(norm.mean.numel())  # one env action: what the standardiser was fitted on
    h, f = pred.history, pred.action_dim // A
    views = [k for k in enc.in_keys]
    episodes = dataset.split(split).tolist()[:max_episodes]
    if not episodes:
        raise ValueError(f"the dataset has no {split!r} episodes; pick another split")
    ctx, blk, fut, tgt, last = [], [], [], [], []
    for e in episodes:
        ep = dataset.episode(int(e))
        L = ep.shape[0]
        z_all = torch.cat(
            [enc.module(*(ep.get(v)[i : i + batch_size] for v in views), return_tokens=False)
             for i in range(0, L, batch_size)]
        )  # fmt: skip
        act = ep.get(keys.ACTION).float()  # [L, A]
        for s in range(f):
            n = (L - s) // f  # kept frames with a full block after them (the last may lack one)
            if n < h + max_k:
                continue
            z = z_all[s : s + n * f : f]  # [n, D]
            b = norm(act[s : s + n * f].reshape(1, n, f * A))[0]  # [n, k·A]
            for i in range(h - 1, n - max_k):
                ctx.append(z[i - h + 1 : i + 1])
                blk.append(b[i - h + 1 : i])
                fut.append(b[i : i + max_k])
                tgt.append(z[i + 1 : i + 1 + max_k])
                last.append(z[i])
    if not ctx:
        raise ValueError(
            f"no {split!r} episode is long enough for a context of {h} frames and {max_k} steps at "
            f"frame skip {f}; lower max_k or use longer episodes"
        )
    ctx, blk, fut, tgt, last = map(torch.stack, (ctx, blk, fut, tgt, last))
    pred_z = torch.cat(
        [rollout_latents(pred, ctx[i : i + batch_size], blk[i : i + batch_size], fut[i : i + batch_size])
         for i in range(0, len(ctx), batch_size)]
    )  # fmt: skip  # [M, K, D]
    sst = (tgt - tgt.mean(0, keepdim=True)).square().sum(-1).sum(0)  # [K]
    sse = (pred_z - tgt).square().sum(-1).sum(0)
    sse_copy = (last[:, None] - tgt).square().sum(-1).sum(0)
    M = len(ctx)
    return {
        "k": list(range(1, max_k + 1)),
        "r2": (1 - sse / sst).tolist(),
        "r2_copy": (1 - sse_copy / sst).tolist(),
        "mse": (sse / M).tolist(),
        "latent_var": (sst / M).tolist(),
        "windows": M,
        "episodes": len(episodes),
    }
