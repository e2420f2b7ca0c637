"""Planning with the world model: the trained predictor as a TorchRL env over latents, CEM on
TorchRL's ``CEMPlanner`` over it, and (see ``docs/planning.md``) the goal protocol it is evaluated
with.

Layering (docs/design.md): above modules / losses / collectors, below experiments and examples.
"""

from tclewm_rl.planning.cem import PLAN, PREV_PLAN, LatentCEMPlanner, bare_cem_plan
from tclewm_rl.planning.latent_env import (
    CTX_ACTION,
    CTX_LATENT,
    CTX_MODULATION,
    CTX_VALID,
    GOAL_LATENT,
    PLAN_STEP,
    LatentPlanningEnv,
    make_latent_env,
    make_start,
    normalized_action_bounds,
)

__all__ = [
    "CTX_ACTION",
    "CTX_LATENT",
    "CTX_MODULATION",
    "CTX_VALID",
    "GOAL_LATENT",
    "PLAN",
    "PLAN_STEP",
    "PREV_PLAN",
    "LatentCEMPlanner",
    "LatentPlanningEnv",
    "bare_cem_plan",
    "make_latent_env",
    "make_start",
    "normalized_action_bounds",
]
