#!/usr/bin/env bash
# Success-vs-training-steps curve of one training config: trains with the
# config's full schedule but stops at each STEP (`unimpa train --until`, then
# resumes), snapshots the run there and evaluates the snapshot in closed loop
# (5 tasks x EPISODES, seed 1). One JSON per point, and a line per point in
# runs/curve/NAME.jsonl ({"step", "average_success", "tasks"}) for plotting.
#
#   scripts/success_curve.sh NAME CONFIG GRAPH STEP [STEP ...]
#   e.g. scripts/success_curve.sh baseline configs/train/small.yml graphs/deploy/metaworld-baseline.yml 1500 3000
#
#   DATA (default data/demo), EPISODES (default 10), SEED (default 1), TRAIN_SET
#   (extra `--set` arguments of the training command, e.g. "--set train.ema=0").
#   Rerun to resume: points already evaluated are kept.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 4 ] || { echo "usage: $0 NAME CONFIG GRAPH STEP [STEP ...]" >&2; exit 2; }
NAME=$1 CONFIG=$2 GRAPH=$3
shift 3
U=./target/debug/unimpa
DATA="${DATA:-data/demo}"
RUN="runs/curve/$NAME"
mkdir -p runs/curve
for STEP in "$@"; do
  SNAP="runs/curve/$NAME@$STEP"
  OUT="runs/curve/$NAME@$STEP.json"
  if [ -e "$OUT" ]; then echo "$OUT exists, kept"; continue; fi
  if [ ! -e "$SNAP/checkpoint/model.safetensors" ]; then
    # shellcheck disable=SC2086
    $U train --config "$CONFIG" --data "$DATA" --out "$RUN" --until "$STEP" ${TRAIN_SET:-}
    rm -rf "$SNAP" && cp -r "$RUN" "$SNAP"
  fi
  $U eval --graph "$GRAPH" --checkpoint "$SNAP" --episodes "${EPISODES:-10}" --seed "${SEED:-1}" --json "$OUT"
  python3 - "$OUT" "$STEP" >> "runs/curve/$NAME.jsonl" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
print(json.dumps({"step": int(sys.argv[2]), "average_success": d["average_success"],
                  "tasks": {t: r["success_rate"] for t, r in d["tasks"].items()}}))
PY
done
