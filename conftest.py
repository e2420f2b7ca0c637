"""Test-session settings shared by tests/ and the doctests in tclewm_rl/."""

import importlib.util
import os

# Headless MuJoCo rendering; EGL works on the CPU through Mesa llvmpipe.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import torch  # noqa: E402

# Two cores here: one intra-op thread per process keeps parallel-env and DDP tests from thrashing.
torch.set_num_threads(int(os.environ.get("TCLEWM_TEST_THREADS", "1")))

# The Meta-World benchmark's doctests need the optional package (scripts/setup.sh installs it unless
# TCLEWM_METAWORLD=0); its tests in tests/ skip themselves without it.
collect_ignore = []
if importlib.util.find_spec("metaworld") is None:
    collect_ignore.append("tclewm_rl/envs/metaworld")
