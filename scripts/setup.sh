#!/usr/bin/env bash
# Sets up a fresh Debian machine for the pack: offscreen GL (EGL + OSMesa, Mesa software), Chromium
# (the browser tests drive ComfyUI's web UI headless), a virtual environment in .venv, torch pinned to
# a CPU-safe build, the pack with its test and FBX extras, and Blender (bpy) in .venv-blender.
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""
if [ "$(id -u)" != "0" ] && command -v sudo >/dev/null 2>&1; then SUDO="sudo"; fi
if command -v apt-get >/dev/null 2>&1; then
  if ! dpkg -s libegl-mesa0 libosmesa6 libgl1-mesa-dri libopengl0 chromium >/dev/null 2>&1; then
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq \
      libegl1 libegl-mesa0 libgl1 libopengl0 libgl1-mesa-dri libosmesa6 chromium >/dev/null
  fi
fi
PY="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q -c constraints.txt torch==2.13.0
.venv/bin/python -m pip install -q -c constraints.txt -e ".[test,fbx]"
.venv/bin/python -m pip check
# Blender as a Python module, the reference the `blender` tests compare with. Its own environment:
# bpy 5.0.1 pins numpy 1.26, the pack's renderer needs numpy 2; the tests run it in a subprocess.
if [ ! -x .venv-blender/bin/python ] || ! .venv-blender/bin/python -c "import bpy" >/dev/null 2>&1; then
  [ -x .venv-blender/bin/python ] || "$PY" -m venv .venv-blender
  .venv-blender/bin/python -m pip install -q -c constraints.txt "bpy==5.0.1"
fi
echo "setup done: .venv ready (torch $(.venv/bin/python -c 'import torch; print(torch.__version__)'))"
