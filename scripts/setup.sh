#!/usr/bin/env bash
# Installs everything tclewm-rl needs on a fresh Debian/Ubuntu machine (run as root or with sudo
# rights): EGL/Mesa for headless MuJoCo rendering, ffmpeg for videos, then the Python package.
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""
[ "$(id -u)" = 0 ] || SUDO="sudo"

export DEBIAN_FRONTEND=noninteractive
need_apt=0
for lib in libEGL.so.1 libEGL_mesa.so.0 libOSMesa.so.8; do
  ldconfig -p | grep -q "$lib" || need_apt=1
done
command -v ffmpeg >/dev/null || need_apt=1
# the docs spell the interpreter `python`; Debian's python3 alone has no such command
py_pkg=""
command -v python >/dev/null || { need_apt=1; py_pkg="python-is-python3"; }
if [ "$need_apt" = 1 ]; then
  $SUDO apt-get update -q
  $SUDO apt-get install -y -q --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libosmesa6 ffmpeg $py_pkg
fi

# torch first and pinned, so that the CPU wheel is taken and nothing pulls a multi-GB CUDA build.
# (GPU users: install the CUDA torch build of your choice first; any 2.5 <= torch < 2.15 works.)
python3 -c "import torch" 2>/dev/null || python3 -m pip install -q --disable-pip-version-check torch==2.13.0

# Meta-World v3 (--suite metaworld; docs/metaworld.md) is installed too, unless TCLEWM_METAWORLD=0.
# Meta-World 3.1.1 pins mujoco==3.3.0 and we pin 4.0.1, so it goes in without its dependencies
# (--no-deps), after the ones it really needs: gymnasium (ours) and the "metaworld" extra (scipy,
# imageio). Its one line that breaks on MuJoCo 4 is mended on our side
# (tclewm_rl/envs/metaworld/mend.py); `pip check` names the ignored pin, which is expected.
extras="${TCLEWM_EXTRAS:-dev}"
[ "${TCLEWM_METAWORLD:-1}" = 0 ] || extras="$extras,metaworld"
python3 -m pip install -q --disable-pip-version-check -e ".[$extras]"
[ "${TCLEWM_METAWORLD:-1}" = 0 ] || python3 -m pip install -q --disable-pip-version-check --no-deps metaworld==3.1.1
