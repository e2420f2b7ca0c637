"""Training loops: world model (Raw / TC LeWM) and behaviour cloning, with shared utilities."""

from tclewm_rl.trainers.bc import BC_PRESETS, BCTrainer, TrainBCConfig, load_bc_policy, train_bc
from tclewm_rl.trainers.compare import CompareConfig, run_comparison
from tclewm_rl.trainers.token_cache import TokenCache
from tclewm_rl.trainers.world_model import (
    TRAIN_PRESETS,
    TrainWMConfig,
    WorldModelTrainer,
    load_world_model,
    train_world_model,
)

__all__ = [
    "BC_PRESETS",
    "BCTrainer",
    "CompareConfig",
    "TrainBCConfig",
    "load_bc_policy",
    "run_comparison",
    "train_bc",
    "TRAIN_PRESETS",
    "TokenCache",
    "TrainWMConfig",
    "WorldModelTrainer",
    "load_world_model",
    "train_world_model",
]
