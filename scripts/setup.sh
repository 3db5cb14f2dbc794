#!/usr/bin/env bash
# Installs what unimpa needs on a fresh Debian machine: EGL/OSMesa for MuJoCo's
# offscreen rendering, a Python venv with the dora CLI + Meta-World, and the
# Rust workspace build. Safe to rerun (each step is skipped when done).
set -euo pipefail
cd "$(dirname "$0")/.."
T0=$SECONDS
STEP_T=$SECONDS
# Prints how long the step that just finished took.
took() { echo "   ($1: $((SECONDS - STEP_T)) s)"; STEP_T=$SECONDS; }

apt_pkgs=(libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libosmesa6 libgles2)
missing=()
for p in "${apt_pkgs[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  echo "== apt: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
  took apt
fi

if [ ! -x .venv/bin/python ]; then
  echo "== python venv (.venv)"
  python3 -m venv .venv
fi
if ! .venv/bin/python -c "import dora, metaworld, mujoco, pyarrow, pandas, PIL, pytest, websockets, msgpack" 2>/dev/null; then
  echo "== pip install -r nodes/requirements.txt"
  .venv/bin/pip install -q --upgrade pip
  .venv/bin/pip install -q -r nodes/requirements.txt
  took pip
fi

# A second environment plays a robot that knows nothing of dora (tests of the
# openpi and iceoryx2 paths): the real openpi-client, which pins numpy < 2, the iceoryx2
# Python bindings, plus Meta-World.
if ! .venv-robot/bin/python -c "import openpi_client, iceoryx2, metaworld, mujoco" 2>/dev/null; then
  echo "== robot-side venv (.venv-robot): pip install -r nodes/robot-requirements.txt"
  python3 -m venv .venv-robot
  .venv-robot/bin/pip install -q --upgrade pip
  .venv-robot/bin/pip install -q -r nodes/robot-requirements.txt
  took "robot venv"
fi

# Build outputs may live in a cache outside the clone (CI keeps it between runs):
# `target` is then a symlink to it, so graph paths like ../../target/debug/x still work.
if [ -n "${UNIMPA_TARGET_CACHE:-}" ] && [ ! -e target ]; then
  mkdir -p "$UNIMPA_TARGET_CACHE"
  ln -s "$UNIMPA_TARGET_CACHE" target
fi

echo "== cargo build --workspace (a cold build compiles ~740 crates: about 24 min on 2 cores)"
cargo build --workspace --quiet
took "cargo build"
echo "setup done in $((SECONDS - T0)) s: activate the environment with  . .venv/bin/activate"
