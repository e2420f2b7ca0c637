"""Planning with the world model: the trained predictor as a TorchRL env over latents, CEM on
TorchRL's ``CEMPlanner`` over it, and (see ``docs/planning.md``) the goal protocol it is evaluated
with.

Layering (docs/design.md): above modules / losses / collectors, below experiments and examples.
"""

# torchrl.envs, imported below, imports MuJoCo, which fixes its GL backend then (tclewm_rl.gl).
from tclewm_rl.gl import default_headless_gl

default_headless_gl()

from tclewm_rl.planning.cem import PLAN, PREV_PLAN, LatentCEMPlanner, bare_cem_plan  # noqa: E402
from tclewm_rl.planning.latent_env import (  # noqa: E402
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
