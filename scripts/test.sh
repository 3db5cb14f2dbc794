#!/usr/bin/env bash
# The test suite: Rust unit + integration tests (including real `dora run`
# graphs with the Meta-World sim) and the Python node tests.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck disable=SC1091
. .venv/bin/activate
export MUJOCO_GL="${MUJOCO_GL:-egl}"
cargo test --workspace
python -m pytest -q nodes tests/python
