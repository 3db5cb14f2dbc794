#!/usr/bin/env bash
# The main job, from a fresh clone: set up, then run the pi0.5-style baseline
# policy in closed loop in Meta-World through the dora deploy graph
# (sim -> vlm-prefix -> flow-denoiser -> chunk-broker -> sim) and print the
# success table per task (also written as JSON).
#
#   CKPT      run directory to evaluate (default: the shipped checkpoints/small)
#   EPISODES  episodes per task (default 10), SEED (default 1: held-out starts)
#   TRAIN=1   first record the demonstrations (data/demo) and train `small`
#             into runs/small (~45 min on 2 cores), then evaluate that run
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# shellcheck disable=SC1091
. .venv/bin/activate
U=./target/debug/unimpa
CKPT="${CKPT:-checkpoints/small}"
if [ "${TRAIN:-0}" = 1 ]; then
  if [ ! -e data/demo/meta/info.json ]; then
    $U data generate --episodes-per-task 10 --image-size 128 --out data/demo
  fi
  $U train --config configs/train/small.yml --data data/demo --out runs/small
  CKPT=runs/small
fi
mkdir -p out
$U eval --graph graphs/deploy/metaworld-baseline.yml --checkpoint "$CKPT" \
  --episodes "${EPISODES:-10}" --seed "${SEED:-1}" --json out/eval-baseline.json
