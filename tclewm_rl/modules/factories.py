"""Where the world model is assembled: plain modules from configs, wrapped as TensorDictModules.

Keys (see ``tclewm_rl.keys``): the encoder reads ``("pixels", view)`` for each configured view
and writes ``"latent"`` (plus ``"cls_tokens"``, ``"patch_tokens"`` when asked); the predictor
reads ``"latent"`` and ``"action"`` and writes ``"pred_latent"``, where ``pred_latent[..., t, :]``
predicts ``latent[..., t + 1, :]``. Both work on any batch shape whose last dim is time for the
predictor (world-model windows are [B, T]).
"""

from __future__ import annotations

from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from tclewm_rl import keys
from tclewm_rl.modules.action_embed import ActionEmbedder
from tclewm_rl.modules.encoder import MultiViewEncoder
from tclewm_rl.modules.predictor import ActionConditionedPredictor, ARPredictor
from tclewm_rl.modules.presets import EncoderConfig, PredictorConfig, WorldModelConfig, get_preset
from tclewm_rl.modules.vit import ViT

__all__ = [
    "make_encoder",
    "make_encoder_module",
    "make_predictor",
    "make_predictor_module",
    "make_vit",
    "make_world_model",
    "parameter_count",
]


def make_vit(cfg: EncoderConfig) -> ViT:
    """The ViT backbone of ``cfg``."""
    return ViT(
        image_size=cfg.image_size,
        patch_size=cfg.patch_size,
        width=cfg.width,
        depth=cfg.depth,
        heads=cfg.heads,
        mlp_ratio=cfg.mlp_ratio,
    )


def make_encoder(cfg: EncoderConfig) -> MultiViewEncoder:
    """Plain multi-view encoder: V view tensors [*, 3, H, W] → (z, cls, patch tokens)."""
    return MultiViewEncoder(
        make_vit(cfg), num_views=len(cfg.views), latent_dim=cfg.latent_dim, proj_hidden=cfg.proj_hidden
    )


def make_predictor(cfg: PredictorConfig, *, latent_dim: int) -> ActionConditionedPredictor:
    """Plain action embedder + predictor: (z [*, T, D], action [*, T, k·7]) → ẑ [*, T, D]."""
    embedder = ActionEmbedder(
        action_dim=cfg.action_dim,
        embed_dim=latent_dim,
        smoothed_dim=cfg.action_smoothed_dim,
        mlp_scale=cfg.action_mlp_scale,
    )
    predictor = ARPredictor(
        latent_dim=latent_dim,
        num_frames=cfg.history,
        depth=cfg.depth,
        heads=cfg.heads,
        dim_head=cfg.dim_head,
        mlp_dim=cfg.mlp_dim,
        proj_hidden=cfg.proj_hidden,
        dropout=cfg.dropout,
        emb_dropout=cfg.emb_dropout,
    )
    return ActionConditionedPredictor(embedder, predictor)


def make_encoder_module(
    cfg: EncoderConfig, *, with_tokens: bool = False, encoder: MultiViewEncoder | None = None
) -> TensorDictModule:
    """``("pixels", view)…`` → ``"latent"`` [*, D], plus tokens with ``with_tokens``.

    The tokens are ``"cls_tokens"`` [*, V, C] and ``"patch_tokens"`` [*, V, P, C].

    Pass ``encoder`` to wrap an existing (e.g. trained, frozen) encoder instead of a fresh one.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> cfg = EncoderConfig(image_size=16, patch_size=8, width=24, depth=1, heads=2, latent_dim=8,
        ...                     proj_hidden=16)
        >>> enc = make_encoder_module(cfg, with_tokens=True)
        >>> px = torch.zeros(2, 3, 3, 16, 16, dtype=torch.uint8)
        >>> td = TensorDict({"pixels": {"agentview": px, "wrist": px}}, batch_size=[2, 3])
        >>> out = enc(td)
        >>> out["latent"].shape, out["cls_tokens"].shape, out["patch_tokens"].shape
        (torch.Size([2, 3, 8]), torch.Size([2, 3, 2, 24]), torch.Size([2, 3, 2, 4, 24]))
    """
    encoder = make_encoder(cfg) if encoder is None else encoder
    if encoder.num_views != len(cfg.views):
        raise ValueError(f"encoder has {encoder.num_views} views but cfg.views={cfg.views}")
    in_keys = [(keys.PIXELS, view) for view in cfg.views]
    if with_tokens:
        return TensorDictModule(
            encoder, in_keys=in_keys, out_keys=[keys.LATENT, keys.CLS_TOKENS, keys.PATCH_TOKENS]
        )
    return TensorDictModule(
        encoder, in_keys=in_keys, out_keys=[keys.LATENT], method_kwargs={"return_tokens": False}
    )


def make_predictor_module(
    cfg: PredictorConfig,
    *,
    latent_dim: int,
    predictor: ActionConditionedPredictor | None = None,
    targets_only: bool = False,
) -> TensorDictModule:
    """``"latent"`` [*, T, D] + ``"action"`` [*, T, k·7] → ``"pred_latent"`` [*, T, D] (t predicts t + 1).

    With ``targets_only`` ``"pred_latent"`` is [*, T-1, D]: only the frames that have a target (see
    :class:`ActionConditionedPredictor`); the tensordict's batch must then not include T.
    """
    predictor = make_predictor(cfg, latent_dim=latent_dim) if predictor is None else predictor
    return TensorDictModule(
        predictor,
        in_keys=[keys.LATENT, keys.ACTION],
        out_keys=[keys.PRED_LATENT],
        method_kwargs={"targets_only": True} if targets_only else None,
    )


def make_world_model(
    cfg: WorldModelConfig | str = "cpu", *, with_tokens: bool = False, targets_only: bool = False
) -> TensorDictSequential:
    """Encoder then predictor as one ``TensorDictSequential``; ``wm["encoder"]``, ``wm["predictor"]``.

    The plain networks are ``wm["encoder"].module`` (:class:`MultiViewEncoder`) and
    ``wm["predictor"].module`` (:class:`ActionConditionedPredictor`). Run it on windows with batch
    shape [B, T]; the losses compare ``pred_latent[:, :-1]`` with ``latent[:, 1:]``. With
    ``targets_only`` the predictor writes only those T-1 predictions (what training needs; run it
    on a tensordict of batch shape [B], as :class:`~tclewm_rl.losses.LeWMLoss` does).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> cfg = WorldModelConfig(
        ...     EncoderConfig(image_size=16, patch_size=8, width=24, depth=1, heads=2, latent_dim=8,
        ...                   proj_hidden=16),
        ...     PredictorConfig(depth=1, heads=2, dim_head=4, mlp_dim=16, proj_hidden=16))
        >>> wm = make_world_model(cfg)
        >>> B, T = 2, 4
        >>> px = torch.zeros(B, T, 3, 16, 16, dtype=torch.uint8)
        >>> td = TensorDict({"pixels": {"agentview": px, "wrist": px}, "action": torch.zeros(B, T, 28)},
        ...                 batch_size=[B, T])
        >>> out = wm(td)
        >>> out["latent"].shape, out["pred_latent"].shape
        (torch.Size([2, 4, 8]), torch.Size([2, 4, 8]))
    """
    if isinstance(cfg, str):
        cfg = get_preset(cfg)
    encoder = make_encoder_module(cfg.encoder, with_tokens=with_tokens)
    predictor = make_predictor_module(cfg.predictor, latent_dim=cfg.latent_dim, targets_only=targets_only)
    return TensorDictSequential({"encoder": encoder, "predictor": predictor})


def parameter_count(module: nn.Module, *, trainable_only: bool = False) -> int:
    """Number of parameters (of ``requires_grad`` ones only with ``trainable_only``)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)
