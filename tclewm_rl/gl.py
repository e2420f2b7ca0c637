"""The one piece of process state the package sets on import: MuJoCo's rendering backend.

MuJoCo picks its OpenGL backend once, when it is first imported (``mujoco.rendering``), from
``MUJOCO_GL``; unset, it picks GLFW, which needs a display. The envs render headless, so the
subpackages whose import loads MuJoCo -- ``envs`` itself, and ``analysis``, ``collectors``,
``data``, ``experiments``, ``losses`` and ``planning``, which import ``torchrl.envs``, which imports
MuJoCo -- call :func:`default_headless_gl` first: ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) become
``egl`` where they are unset (EGL works on CPUs through Mesa llvmpipe). A backend the user set is
kept. Importing ``tclewm_rl`` alone, or a subpackage that does not load MuJoCo, sets nothing
(``tests/test_package_import.py`` checks both).
"""

from __future__ import annotations

import os

__all__ = ["default_headless_gl"]


def default_headless_gl() -> None:
    """``MUJOCO_GL=egl`` and ``PYOPENGL_PLATFORM=$MUJOCO_GL`` where unset, before MuJoCo is imported."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
