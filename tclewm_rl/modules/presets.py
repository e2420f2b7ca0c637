"""Typed, validated size configs of the world model, and the named presets ``cpu`` and ``paper``.

``paper`` is the LeWM architecture the paper keeps unchanged (public LeWM config
``config/train/model/lewm.yaml``: HF ViT-Tiny, patch 14 at 224 px, D = 192; predictor 6 blocks,
16 heads × 64, MLP 2048, dropout 0.1; projectors with hidden width 2048). ``cpu`` is the default:
a small model for two 64-px views that trains a few thousand steps in minutes on a 2-core CPU.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from tclewm_rl import keys

__all__ = [
    "EncoderConfig",
    "PREDICTOR_HISTORY",
    "PRESETS",
    "PredictorConfig",
    "WorldModelConfig",
    "get_preset",
]

PREDICTOR_HISTORY = 3  # h, context latents of the predictor (paper Table "hyperparameters")


def _positive(obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{type(obj).__name__}.{name}={value!r} must be a positive int")


def _probability(obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not 0.0 <= value < 1.0:
            raise ValueError(f"{type(obj).__name__}.{name}={value!r} must be in [0, 1)")


@dataclass
class EncoderConfig:
    """Multi-view ViT encoder.

    Args:
        image_size: H = W of every view (the dataset's render size must match).
        patch_size: ViT patch side; must divide ``image_size``.
        width: ViT token width C.
        depth: ViT blocks.
        heads: ViT heads; must divide ``width``.
        mlp_ratio: ViT feed-forward width / token width.
        views: camera names, read as ``("pixels", view)``; the ViT is shared across them.
        latent_dim: D, width of the latent z.
        proj_hidden: hidden width of the projector MLP (LeWM: 2048).
    """

    image_size: int = 64
    patch_size: int = 8
    width: int = 96
    depth: int = 3
    heads: int = 3
    mlp_ratio: float = 4.0
    views: tuple[str, ...] = keys.CAMERAS
    latent_dim: int = 128
    proj_hidden: int = 512

    def __post_init__(self) -> None:
        self.views = tuple(self.views)
        _positive(self, "image_size", "patch_size", "width", "depth", "heads", "latent_dim", "proj_hidden")
        if self.image_size % self.patch_size:
            raise ValueError(
                f"EncoderConfig: image_size={self.image_size} is not divisible by "
                f"patch_size={self.patch_size}; "
                f"pick a patch size that divides the image size (e.g. 8 for 64 px, 14 for 224 px)"
            )
        if self.width % self.heads:
            raise ValueError(f"EncoderConfig: width={self.width} must be divisible by heads={self.heads}")
        if self.mlp_ratio <= 0:
            raise ValueError(f"EncoderConfig: mlp_ratio={self.mlp_ratio} must be > 0")
        if not self.views or len(set(self.views)) != len(self.views):
            raise ValueError(f"EncoderConfig: views={self.views} must be a non-empty tuple of distinct names")

    @property
    def num_patches(self) -> int:
        """P, patches per view."""
        return (self.image_size // self.patch_size) ** 2


@dataclass
class PredictorConfig:
    """Action embedder and autoregressive predictor.

    Args:
        action_dim: values per step of the frame-skip-stacked actions, k·A (28 for k = 4 and our
            suites' A = 7).
        raw_action_dim: A, the size of one env action (the benchmark's ``spec.action_dim``), so that
            ``frame_skip = action_dim // A`` is read, not guessed; ``None``: 7 (configs written
            before it was recorded, all on our suites).
        history: h, context latents (the positional embedding length).
        depth: AdaLN-zero blocks.
        heads, dim_head: attention heads and width per head.
        mlp_dim: feed-forward hidden width.
        dropout: dropout inside the blocks.
        emb_dropout: dropout after the positional embedding.
        proj_hidden: hidden width of the output projector MLP.
        action_smoothed_dim: channels of the action embedder's 1×1 convolution (LeWM: 10).
        action_mlp_scale: hidden width of the action embedder MLP, in units of D (LeWM: 4).
    """

    action_dim: int = 4 * keys.ACTION_DIM
    history: int = PREDICTOR_HISTORY
    depth: int = 2
    heads: int = 4
    dim_head: int = 32
    mlp_dim: int = 512
    dropout: float = 0.1
    emb_dropout: float = 0.0
    proj_hidden: int = 512
    action_smoothed_dim: int = 10
    action_mlp_scale: int = 4
    raw_action_dim: int | None = None

    def __post_init__(self) -> None:
        _positive(
            self, "action_dim", "history", "depth", "heads", "dim_head", "mlp_dim", "proj_hidden",
            "action_smoothed_dim", "action_mlp_scale",
        )  # fmt: skip
        _probability(self, "dropout", "emb_dropout")
        if self.raw_action_dim is not None and (
            not isinstance(self.raw_action_dim, int) or self.raw_action_dim < 1
        ):
            raise ValueError(f"PredictorConfig: raw_action_dim={self.raw_action_dim!r} must be an int >= 1")
        if self.action_dim % self.step_action_dim:
            raise ValueError(
                f"PredictorConfig: action_dim={self.action_dim} must be a multiple of {self.step_action_dim} "
                f"(frame skip k times the {self.step_action_dim}-D action)"
            )

    @property
    def step_action_dim(self) -> int:
        """A, the size of one env action (``raw_action_dim``, 7 where a config predates it)."""
        return self.raw_action_dim if self.raw_action_dim is not None else keys.ACTION_DIM

    @property
    def frame_skip(self) -> int:
        """k, raw actions stacked per kept frame."""
        return self.action_dim // self.step_action_dim


@dataclass
class WorldModelConfig:
    """Encoder + predictor sizes; ``get_preset(name)`` gives the named ones.

    Examples:
        >>> cfg = get_preset("cpu")
        >>> cfg.encoder.latent_dim, cfg.predictor.history
        (128, 3)
        >>> WorldModelConfig(encoder=EncoderConfig(image_size=64, patch_size=14))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: EncoderConfig: image_size=64 is not divisible by patch_size=14; pick a patch size ...
    """

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)

    def __post_init__(self) -> None:
        if isinstance(self.encoder, dict):
            self.encoder = EncoderConfig(**self.encoder)
        if isinstance(self.predictor, dict):
            self.predictor = PredictorConfig(**self.predictor)
        if not isinstance(self.encoder, EncoderConfig) or not isinstance(self.predictor, PredictorConfig):
            raise TypeError(
                f"WorldModelConfig wants an EncoderConfig and a PredictorConfig (or dicts), got "
                f"{type(self.encoder).__name__} and {type(self.predictor).__name__}"
            )

    @property
    def latent_dim(self) -> int:
        return self.encoder.latent_dim

    def to_dict(self) -> dict:
        """Plain dict (for checkpoints); ``WorldModelConfig(**d)`` rebuilds it."""
        return dataclasses.asdict(self)


def _cpu() -> WorldModelConfig:
    # Sized by benchmarks/model_flops.py on this 2-core AMX CPU (one thread): ~100-250 ms per
    # forward+backward step at B = 32, T = 4, two 64-px views (see the report in the README).
    return WorldModelConfig(EncoderConfig(), PredictorConfig())


def _paper() -> WorldModelConfig:
    return WorldModelConfig(
        EncoderConfig(
            image_size=224, patch_size=14, width=192, depth=12, heads=3, latent_dim=192, proj_hidden=2048
        ),
        PredictorConfig(depth=6, heads=16, dim_head=64, mlp_dim=2048, dropout=0.1, proj_hidden=2048),
    )


PRESETS = {"cpu": _cpu, "paper": _paper}


def get_preset(name: str) -> WorldModelConfig:
    """A fresh config of the named preset (``"cpu"`` (default size) or ``"paper"``)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown world-model preset {name!r}; choose one of {sorted(PRESETS)}") from None
