#!/usr/bin/env bash
# The main job, from a fresh clone: set up, then run the UniMPA policy in
# closed loop in Meta-World through the dora deploy graph
# graphs/deploy/metaworld.yml (sim -> vlm-prefix -> world-expert ->
# flow-denoiser <- action-prior -> chunk-broker -> safety-envelope -> sim)
# and print the success table per task (also written as JSON).
#
#   CKPT      run directory to evaluate (default: the shipped checkpoints/unimpa-mw-reach300-dart,
#             UniMPA's model trained on 100 demonstrations per task and 283 DART-style reach
#             demonstrations, with the privileged head; the full stage-2 run is checkpoints/unimpa-small-pix)
#   EPISODES  episodes per task (default 10), SEED (default 1: held-out starts)
#   BASELINE=1  the pi0.5-style baseline instead (graphs/deploy/metaworld-baseline.yml,
#             checkpoints/small-mw-reach300-dart, the same data and head)
#   TRAIN=1   (baseline) first record the demonstrations (data/demo) and train
#             `small` into runs/small (14 min on 2 cores with a warm build), then evaluate that run
set -euo pipefail
cd "$(dirname "$0")/.."
U=./target/debug/unimpa
GRAPH=graphs/deploy/metaworld.yml
NAME=unimpa
DEFAULT_CKPT=checkpoints/unimpa-mw-reach300-dart
if [ "${BASELINE:-0}" = 1 ] || [ "${TRAIN:-0}" = 1 ]; then
  GRAPH=graphs/deploy/metaworld-baseline.yml
  NAME=baseline
  DEFAULT_CKPT=checkpoints/small-mw-reach300-dart
fi
CKPT="${CKPT:-$DEFAULT_CKPT}"
# Building only what the graph runs (the CLI and its nodes) is what makes a cold start short;
# TRAIN=1 records and trains too, so it builds everything.
if [ "${TRAIN:-0}" = 1 ]; then bash scripts/setup.sh; else bash scripts/setup.sh --demo "$GRAPH"; fi
# shellcheck disable=SC1091
. .venv/bin/activate
if [ "${TRAIN:-0}" = 1 ]; then
  if [ ! -e data/demo/meta/info.json ]; then
    $U data generate --episodes-per-task 10 --image-size 128 --out data/demo
  fi
  $U train --config configs/train/small.yml --data data/demo --out runs/small
  CKPT=runs/small
fi
mkdir -p out
$U eval --graph "$GRAPH" --checkpoint "$CKPT" \
  --episodes "${EPISODES:-10}" --seed "${SEED:-1}" --json "out/eval-$NAME.json"
