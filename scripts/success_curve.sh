#!/usr/bin/env bash
# Success-vs-training-steps curve of one training run: trains the config in the
# background with `train.snapshot_every=EVERY` (the run keeps a loadable copy of
# its weights every EVERY steps, runs/curve/NAME/snapshots/step-NNNNNN) and, while
# it trains, evaluates each snapshot in closed loop as it appears (5 tasks x
# EPISODES, validation seed 2 by default). Training is single-threaded, so the
# evaluation runs on the other core. One JSON per point, and a line per point in
# runs/curve/NAME.jsonl ({"step", "average_success", "tasks"}) for
# `unimpa curve runs/curve/NAME.jsonl`.
#
#   scripts/success_curve.sh NAME CONFIG GRAPH EVERY
#   e.g. scripts/success_curve.sh long configs/train/small-recipe.yml graphs/deploy/metaworld-baseline.yml 2500
#
#   DATA (default data/mw100), EPISODES (default 20), SEED (default 2), TRAIN_SET
#   (extra `--set` arguments of the training command, e.g. "--set train.steps=15000"),
#   EVAL_SET (extra arguments of `unimpa eval`, e.g. "--set PRIOR=off --set BANK=...").
#   Rerun to resume: the training continues from its checkpoint and points already
#   evaluated are kept.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -eq 4 ] || { echo "usage: $0 NAME CONFIG GRAPH EVERY" >&2; exit 2; }
NAME=$1 CONFIG=$2 GRAPH=$3 EVERY=$4
U=./target/debug/unimpa
DATA="${DATA:-data/mw100}"
RUN="runs/curve/$NAME"
mkdir -p runs/curve
# shellcheck disable=SC2086
# One training thread (train.workers=1): the evaluations take the other core.
$U train --config "$CONFIG" --data "$DATA" --out "$RUN" --set "train.snapshot_every=$EVERY" --set train.workers=1 ${TRAIN_SET:-} \
  > "runs/curve/$NAME.train.log" 2>&1 &
TRAIN_PID=$!
trap 'kill $TRAIN_PID 2>/dev/null || true' INT TERM
echo "training $RUN in the background (pid $TRAIN_PID, log runs/curve/$NAME.train.log)"

evaluate() { # SNAPSHOT_DIR STEP
  local out="runs/curve/$NAME@$2.json"
  [ -e "$out" ] && return 0
  echo "== step $2: evaluating $1"
  # shellcheck disable=SC2086
  $U eval --graph "$GRAPH" --checkpoint "$1" --episodes "${EPISODES:-20}" --seed "${SEED:-2}" --json "$out.partial" ${EVAL_SET:-}
  mv "$out.partial" "$out"
  python3 - "$out" "$2" >> "runs/curve/$NAME.jsonl" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
print(json.dumps({"step": int(sys.argv[2]), "average_success": d["average_success"],
                  "average_ci95": d.get("average_ci95"),
                  "tasks": {t: r["success_rate"] for t, r in d["tasks"].items()}}))
PY
}

while :; do
  running=0
  kill -0 "$TRAIN_PID" 2>/dev/null && running=1
  found=0
  for snap in "$RUN"/snapshots/step-*; do
    [ -d "$snap" ] || continue
    step=$((10#${snap##*step-}))
    if [ ! -e "runs/curve/$NAME@$step.json" ]; then
      evaluate "$snap" "$step"
      found=1
    fi
  done
  if [ "$running" = 0 ] && [ "$found" = 0 ]; then break; fi
  [ "$found" = 0 ] && sleep 20
done
wait "$TRAIN_PID" || { echo "training failed: see runs/curve/$NAME.train.log" >&2; exit 1; }
echo "curve: runs/curve/$NAME.jsonl"
