"""A planning cost whitened by the world model's own latent statistics (issue #37, item 4).

The planner's cost is the squared L2 distance between the last predicted latent and the goal's
(LeWM's). SIGReg on z pushes Raw LeWM's latent towards N(0, I), where that L2 is nearly a whitened
distance already; TC-LeWM regularises the residual instead, and its latent can be far from isotropic
(a few directions holding most of the variance), so its L2 weighs those directions alone. The control:
the Mahalanobis distance under the model's own latent covariance over its training frames,

    cost = (ẑ − z_goal)ᵀ Σ⁻¹ (ẑ − z_goal) = ‖(ẑ − z_goal) W‖²,  W = L⁻ᵀ,  Σ + ε·(tr Σ / D)·I = L Lᵀ,

with a ridge ε relative to the mean eigenvalue (default 1e-3) so that directions the training frames
never move are not amplified without bound. :func:`latent_whitening` computes W from the training
split of a dataset; :class:`~tclewm_rl.planning.latent_env.LatentPlanningEnv` takes it as
``cost_transform``.
"""

from __future__ import annotations

import torch

__all__ = ["latent_whitening", "whitening_from_latents"]


def whitening_from_latents(z: torch.Tensor, *, ridge: float = 1e-3) -> torch.Tensor:
    """``W`` [D, D] with ``‖d W‖² = dᵀ (Σ + ridge·(tr Σ / D)·I)⁻¹ d`` for the covariance Σ of ``z`` [N, D].

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> z = torch.randn(20000, 3, generator=g) * torch.tensor([1.0, 10.0, 0.1])
        >>> W = whitening_from_latents(z, ridge=0.0)
        >>> (z @ W).std(0).round(decimals=1).tolist()  # unit variance in every direction
        [1.0, 1.0, 1.0]
    """
    if z.dim() != 2 or z.shape[0] < 2:
        raise ValueError(f"z must be [N >= 2, D] latents, got {tuple(z.shape)}")
    if ridge < 0:
        raise ValueError(f"{ridge=} must be >= 0")
    z = z.double()
    D = z.shape[1]
    cov = torch.cov(z.T).reshape(D, D)
    cov = cov + ridge * cov.diagonal().mean().clamp_min(1e-12) * torch.eye(D, dtype=cov.dtype)
    try:
        L = torch.linalg.cholesky(cov)
    except RuntimeError as e:  # torch.linalg.LinAlgError
        raise ValueError(
            f"the latent covariance is singular ({D} dimensions from {z.shape[0]} frames): use more frames "
            "or a ridge > 0"
        ) from e
    # d W with W = L^-T: ||d L^-T||^2 = d (L L^T)^-1 d^T
    return torch.linalg.inv(L).T.float().contiguous()


@torch.no_grad()
def latent_whitening(
    world_model, dataset, *, frames: int = 4096, split: str = "train", ridge: float = 1e-3, seed: int = 0,
    batch_size: int = 256,
) -> dict:  # fmt: skip
    """The whitening of a loaded world model's latents over ``frames`` frames of ``dataset``'s ``split``
    (the episodes it was trained on), drawn evenly at random with ``seed``.

    Returns ``{"W": [D, D], "frames": n, "episodes": e, "effective_dims": (tr Σ)² / tr Σ², "ridge"}``.
    """
    enc = world_model["encoder"]
    views = list(enc.in_keys)
    episodes = dataset.split(split).tolist()
    if not episodes:
        raise ValueError(f"the dataset has no {split!r} episodes to take the latent statistics from")
    lengths = dataset.episode_lengths[episodes]
    total = int(lengths.sum())
    n = min(int(frames), total)
    if n < 2:
        raise ValueError(f"{frames=}: at least 2 frames are needed for a covariance")
    g = torch.Generator().manual_seed(seed)
    pick = torch.randperm(total, generator=g)[:n].sort().values  # positions over the split's frames
    starts = torch.cumsum(lengths, 0) - lengths
    zs = []
    for j, e in enumerate(episodes):
        inside = pick[(pick >= starts[j]) & (pick < starts[j] + lengths[j])] - starts[j]
        if not len(inside):
            continue
        ep = dataset.episode(int(e))
        for i in range(0, len(inside), batch_size):
            idx = inside[i : i + batch_size]
            zs.append(enc.module(*(ep.get(v)[idx] for v in views), return_tokens=False).float().cpu())
    z = torch.cat(zs)
    cov = torch.cov(z.double().T)
    eig = torch.linalg.eigvalsh(cov).clamp_min(0)
    return {
        "W": whitening_from_latents(z, ridge=ridge),
        "frames": int(z.shape[0]),
        "episodes": len(episodes),
        "effective_dims": float(eig.sum() ** 2 / eig.square().sum()),
        "ridge": ridge,
    }


def model_whitening(meta: dict, world_model, *, frames: int = 4096, seed: int = 0) -> dict:
    """:func:`latent_whitening` over the training split of the dataset a loaded world model was
    trained on (its checkpoint metadata, :func:`tclewm_rl.checkpoints.load_world_model`)."""
    from pathlib import Path

    from tclewm_rl.data import DemoDataset

    path = Path(str((meta.get("dataset") or {}).get("path", "")))
    if not str(path) or not path.exists():
        raise FileNotFoundError(
            f"the whitened cost needs the world model's training data, {str(path)!r}, which is not there: "
            "plan where the dataset is, or use --cost l2"
        )
    out = latent_whitening(world_model, DemoDataset.open(path), frames=frames, seed=seed)
    out["dataset"] = str(path)
    return out
