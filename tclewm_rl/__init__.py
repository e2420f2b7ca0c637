"""tclewm-rl: pixel world models with SIGReg on the latent (Raw LeWM) or on the temporally
centered residual (TC-LeWM), built on TorchRL, and the tools to measure what those
representations are worth for robot policy learning.

Subpackages: ``envs`` (LIBERO-shaped dm_control benchmark), ``collectors`` (demonstrations and
closed-loop evaluation through TorchRL collectors), ``data`` (windowed replay buffers on disk,
MCAP/HDF5), ``modules`` (encoder, predictor, BC head), ``losses`` (SIGReg, prediction, LeWM,
flow-matching BC), ``trainers`` and ``analysis``.

Importing the package changes no global state: no environment variable, no thread count, no
thread. ``tclewm_rl.envs`` (imported by what simulates or renders) defaults ``MUJOCO_GL`` and
``PYOPENGL_PLATFORM`` to ``egl`` where they are unset, since MuJoCo picks its GL backend when it is
first imported. The CPU thread policy is the command-line entry points' (and an explicit
:func:`tclewm_rl.threads.use_thread_policy` call's), never an import's.
"""

__version__ = "0.1.0"
