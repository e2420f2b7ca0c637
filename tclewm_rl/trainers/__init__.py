"""Training loops: world model (Raw / TC LeWM) and behaviour cloning, with shared utilities."""

from tclewm_rl.trainers.token_cache import TokenCache
from tclewm_rl.trainers.world_model import (
    TRAIN_PRESETS,
    TrainWMConfig,
    WorldModelTrainer,
    load_world_model,
    train_world_model,
)

__all__ = [
    "TRAIN_PRESETS",
    "TokenCache",
    "TrainWMConfig",
    "WorldModelTrainer",
    "load_world_model",
    "train_world_model",
]
