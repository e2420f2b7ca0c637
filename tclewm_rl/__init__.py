"""tclewm-rl: pixel world models with SIGReg on the latent (Raw LeWM) or on the temporally
centered residual (TC-LeWM), built on TorchRL, and the tools to measure what those
representations are worth for robot policy learning.

Subpackages: ``envs`` (LIBERO-shaped dm_control benchmark), ``collectors`` (demonstrations and
closed-loop evaluation through TorchRL collectors), ``data`` (windowed replay buffers on disk,
MCAP/HDF5), ``modules`` (encoder, predictor, BC head), ``losses`` (SIGReg, prediction, LeWM,
flow-matching BC), ``trainers`` and ``analysis``.
"""

import os as _os

# Headless MuJoCo rendering by default (EGL works on CPUs through Mesa llvmpipe). torchrl imports
# MuJoCo when it is imported, and MuJoCo picks its GL backend then, so this must run first.
_os.environ.setdefault("MUJOCO_GL", "egl")
_os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])

# The CPU thread policy (a short OpenMP spin-wait, see tclewm_rl.threads) must be in the
# environment before torch loads libgomp, i.e. before any import below that pulls in torch.
from tclewm_rl.threads import apply_openmp_policy as _apply_openmp_policy  # noqa: E402

_apply_openmp_policy()

__version__ = "0.1.0"
