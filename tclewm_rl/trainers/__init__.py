"""Training loops: world model (Raw / TC LeWM) and behaviour cloning, with shared utilities."""

from tclewm_rl.trainers.bc import BC_PRESETS, BCTrainer, TrainBCConfig, load_bc_policy, train_bc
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
    "TrainBCConfig",
    "load_bc_policy",
    "train_bc",
    "TRAIN_PRESETS",
    "TokenCache",
    "TrainWMConfig",
    "WorldModelTrainer",
    "load_world_model",
    "train_world_model",
]


def __getattr__(name: str):
    # The comparison moved to tclewm_rl.experiments, the layer above this one (issue 22): its old
    # names here are loaded only when asked for, so importing the trainers never imports it.
    if name in ("CompareConfig", "run_comparison"):
        import warnings

        from tclewm_rl.experiments import comparison

        warnings.warn(
            f"tclewm_rl.trainers.{name} moved to tclewm_rl.experiments.{name}; import it from there",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(comparison, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
