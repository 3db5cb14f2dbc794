#!/usr/bin/env bash
# The main job, from a fresh clone: set up, then record scripted-expert
# demonstrations of the 5 default Meta-World tasks as a LeRobot v3.0 dataset
# and print what was recorded. (Later issues turn this into the closed-loop
# policy demo.)  OUT (default data/demo) and EPISODES (default 10 per task).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# shellcheck disable=SC1091
. .venv/bin/activate
OUT="${OUT:-data/demo}"
EPISODES="${EPISODES:-10}"
if [ -e "$OUT/meta/info.json" ]; then
  echo "$OUT already holds a dataset:"
  ./target/debug/unimpa data info "$OUT"
  echo "(remove it or set OUT=... to record a new one)"
  exit 0
fi
./target/debug/unimpa data generate --episodes-per-task "$EPISODES" --image-size 128 --out "$OUT"
./target/debug/unimpa graph check graphs/data/generate.yml
