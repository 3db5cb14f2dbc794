#!/usr/bin/env bash
# Issue H item 6: success of the baseline against the number of demonstrations per
# task, one training seed, the same recipe and budget at every point
# (configs/train/small-recipe.yml without the shift, EMA 0.999, STEPS x 32 samples),
# each trained on the first N episodes per task of one recording (data.episodes_per_task)
# and evaluated in closed loop on the validation seed.
#
#   scripts/data_scaling.sh            # DATA=data/mw100 DEMOS="10 25 50 100" STEPS=5000 EPISODES=20 SEED=2
#
# Resumable: a finished training (runs/scaling/nN/done) and a finished evaluation
# (results/scaling/nN.json) are kept; a stopped training resumes from its checkpoint.
# A point may reuse an earlier run of the same recipe through REUSE_<N>=RUN_DIR
# (e.g. REUSE_100=runs/recipe/no-shift, the recipe table's 5000-step run on all 100), and
# a point whose evaluation is already in $OUT is not trained again.
# Writes results/scaling/scaling.md (table) and scaling.jsonl + scaling.png
# (x = demonstrations per task, y = average success; drawn by `unimpa curve`).
set -euo pipefail
cd "$(dirname "$0")/.."
U=./target/debug/unimpa
CFG="${CFG:-configs/train/small-recipe.yml}"
GRAPH="${GRAPH:-graphs/deploy/metaworld-baseline.yml}"
DATA="${DATA:-data/mw100}"
DEMOS="${DEMOS:-10 25 50 100}"
STEPS="${STEPS:-5000}"
EPISODES="${EPISODES:-20}"
SEED="${SEED:-2}"
RUNS="${RUNS:-runs/scaling}"
OUT="${OUT:-results/scaling}"
mkdir -p "$RUNS" "$OUT"

for n in $DEMOS; do
  reuse_var="REUSE_$n"
  run="${!reuse_var:-$RUNS/n$n}"
  if [ ! -e "$OUT/n$n.json" ] && [ ! -e "$run/done" ] && [ -z "${!reuse_var:-}" ]; then
    echo "== $n demonstrations per task: training $run"
    $U train --config "$CFG" --data "$DATA" --out "$run" --steps "$STEPS" \
      --set data.augment.shift=0 --set "data.episodes_per_task=$n" > "$RUNS/n$n.train.log" 2>&1
    touch "$run/done"
  fi
  if [ ! -e "$OUT/n$n.json" ]; then
    echo "== $n demonstrations per task: evaluating $run (seed $SEED, $EPISODES episodes per task)"
    $U eval --graph "$GRAPH" --checkpoint "$run" --episodes "$EPISODES" --seed "$SEED" --json "$OUT/n$n.json.partial"
    mv "$OUT/n$n.json.partial" "$OUT/n$n.json"
  fi
done

python3 - "$OUT" $DEMOS <<'PY'
import json, sys
out, demos = sys.argv[1], [int(n) for n in sys.argv[2:]]
rows, lines = [], []
tasks = None
for n in demos:
    d = json.load(open(f"{out}/n{n}.json"))
    tasks = tasks or sorted(d["tasks"])
    lo, hi = d.get("average_ci95", [float("nan")] * 2)
    cells = " | ".join(f"{100 * d['tasks'][t]['success_rate']:.0f}" for t in tasks)
    rows.append(f"| {n} | {cells} | {100 * d['average_success']:.1f}% ({100 * lo:.0f}-{100 * hi:.0f}) |")
    lines.append(json.dumps({"step": n, "average_success": d["average_success"], "average_ci95": [lo, hi]}))
with open(f"{out}/scaling.md", "w") as f:
    f.write("| demos per task | " + " | ".join(tasks) + " | average (95%) |\n")
    f.write("|---:|" + "---:|" * len(tasks) + "---:|\n")
    f.write("\n".join(rows) + "\n")
with open(f"{out}/scaling.jsonl", "w") as f:
    f.write("\n".join(lines) + "\n")
print(open(f"{out}/scaling.md").read())
PY
$U curve --run "scaling=$OUT/scaling.jsonl" --out "$OUT/scaling.png" > /dev/null
echo "wrote $OUT/scaling.md, $OUT/scaling.png"
