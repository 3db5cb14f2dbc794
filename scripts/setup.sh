#!/usr/bin/env bash
# Installs what unimpa needs on a fresh Debian machine: EGL/OSMesa for MuJoCo's
# offscreen rendering, a Python venv with the dora CLI + Meta-World, and the
# Rust workspace build. Safe to rerun (each step is skipped when done).
#
#   bash scripts/setup.sh               everything the tests need (CI runs this)
#   bash scripts/setup.sh --demo GRAPH  only what running GRAPH needs (scripts/demo.sh):
#                                       the CLI without the iceoryx2 bridge and the
#                                       graph's own nodes; no robot-side venv
#
# The cargo build runs in the background while the Python environments install
# and prints a progress line every 50 crates.
set -euo pipefail
cd "$(dirname "$0")/.."
DEMO_GRAPH=""
if [ "${1:-}" = "--demo" ]; then
  DEMO_GRAPH="${2:?usage: setup.sh --demo GRAPH}"
  [ -f "$DEMO_GRAPH" ] || { echo "setup.sh: graph file $DEMO_GRAPH does not exist" >&2; exit 2; }
fi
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

# Build outputs may live in a cache outside the clone (CI keeps it between runs):
# `target` is then a symlink to it, so graph paths like ../../target/debug/x still work.
if [ -n "${UNIMPA_TARGET_CACHE:-}" ] && [ ! -e target ]; then
  mkdir -p "$UNIMPA_TARGET_CACHE"
  ln -s "$UNIMPA_TARGET_CACHE" target
fi

# Once the workspace has been built (the tests' setup), keep building all of it, so the CLI
# is not rebuilt without the bridge and then with it again.
if [ -n "$DEMO_GRAPH" ] && [ ! -e target/debug/iceoryx2-bridge ]; then
  # The CLI (without the iceoryx2 bridge, which only a robot process needs) and the nodes
  # GRAPH starts (`path: ../../target/debug/NAME`).
  read -r -a nodes <<<"$(grep -o 'target/debug/[A-Za-z0-9_-]*' "$DEMO_GRAPH" | sed 's|target/debug/||' | sort -u | tr '\n' ' ')"
  BUILD=(cargo build -p unimpa --no-default-features)
  for n in "${nodes[@]}"; do BUILD+=(-p "$n"); done
  echo "== ${BUILD[*]} (in the background; a cold build is ~11 min on 2 cores)"
else
  BUILD=(cargo build --workspace)
  echo "== cargo build --workspace (in the background; a cold build is ~20 min on 2 cores)"
fi
BUILD_T0=$SECONDS
# Cargo's own lines, less one `Compiling` line per crate: a count every 50 crates instead
# (a bash loop, not awk: mawk reads a pipe in blocks and would print the counts late).
(
  shopt -s lastpipe
  n=0
  "${BUILD[@]}" --color never 2>&1 | while IFS= read -r line; do
    if [[ $line =~ ^\ *(Compiling|Fresh|Checking|Downloading|Downloaded|Locking|Adding|Updating|Blocking)\  ]]; then
      if [ "${BASH_REMATCH[1]}" = Compiling ] && [ $((++n % 50)) -eq 0 ]; then
        echo "   cargo: $n crates compiled ($((SECONDS - BUILD_T0)) s)"
      fi
    else
      echo "$line"
    fi
  done
  echo "   cargo: $n crates compiled in all"
) &
CARGO_PID=$!
trap 'pkill -P "$CARGO_PID" 2>/dev/null; kill "$CARGO_PID" 2>/dev/null || true' EXIT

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
if [ -z "$DEMO_GRAPH" ] && ! .venv-robot/bin/python -c "import openpi_client, iceoryx2, metaworld, mujoco" 2>/dev/null; then
  echo "== robot-side venv (.venv-robot): pip install -r nodes/robot-requirements.txt"
  python3 -m venv .venv-robot
  .venv-robot/bin/pip install -q --upgrade pip
  .venv-robot/bin/pip install -q -r nodes/robot-requirements.txt
  took "robot venv"
fi

if ! wait "$CARGO_PID"; then
  trap - EXIT
  echo "setup.sh: ${BUILD[*]} failed (its errors are above)" >&2
  exit 1
fi
trap - EXIT
STEP_T=$BUILD_T0
took "cargo build (beside the Python installs)"
echo "setup done in $((SECONDS - T0)) s: activate the environment with  . .venv/bin/activate"
