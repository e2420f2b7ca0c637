"""Tiny world-model configs shared by the module tests (fast on one CPU thread)."""

import pytest
import torch
from tensordict import TensorDict

from tclewm_rl import keys
from tclewm_rl.modules import EncoderConfig, PredictorConfig, WorldModelConfig


@pytest.fixture
def tiny_cfg() -> WorldModelConfig:
    return WorldModelConfig(
        EncoderConfig(image_size=16, patch_size=8, width=24, depth=2, heads=2, latent_dim=12, proj_hidden=32),
        PredictorConfig(depth=2, heads=2, dim_head=8, mlp_dim=32, proj_hidden=32, dropout=0.0),
    )


def _make_window(cfg: WorldModelConfig, B: int = 3, T: int = 4, seed: int = 0) -> TensorDict:
    """A synthetic [B, T] world-model window with uint8 views and stacked actions."""
    g = torch.Generator().manual_seed(seed)
    e = cfg.encoder
    shape = (B, T, 3, e.image_size, e.image_size)
    pixels = {v: torch.randint(0, 256, shape, dtype=torch.uint8, generator=g) for v in e.views}
    action = torch.randn(B, T, cfg.predictor.action_dim, generator=g)
    return TensorDict({keys.PIXELS: pixels, keys.ACTION: action}, batch_size=[B, T])


@pytest.fixture
def make_window():
    """``make_window(cfg, B=3, T=4, seed=0)`` → a synthetic [B, T] window."""
    return _make_window
