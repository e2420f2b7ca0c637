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

__version__ = "0.1.0"
