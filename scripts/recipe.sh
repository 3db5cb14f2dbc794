#!/usr/bin/env bash
# Issue H item 3: each part of the training recipe (configs/train/small-recipe.yml)
# measured on and off at one fixed budget, in closed loop on the validation seed.
#
#   scripts/recipe.sh            # DATA=data/mw100 STEPS=5000 EPISODES=20 SEED=2
#
# Training runs (same data, same steps, same seed; only the part differs):
#   full       the recipe: random shift 4 px + EMA 0.999
#   no-shift   --set data.augment.shift=0
# Parts that need no new training are evaluated on the `full` run:
#   no-ema     the same run's raw weights (checkpoint/model.safetensors)
#   replan-2   REPLAN_STEPS=2 (the broker replans every 2 steps instead of 5)
#   ensemble   REPLAN_STEPS=1 ENSEMBLE=0.1 (ACT temporal ensembling)
# Vision resolution, on the better no-shift recipe (separate training runs):
#   tok128     128 px views in 16 px patches: 64 tokens per view instead of 16
#   stem128    128 px views through the hMLP stem, 16 tokens per view, no shift
# Privileged supervision, on the no-shift recipe (needs a dataset recorded with
# observation.environment_state, as `unimpa data generate` does):
#   privileged the privileged head regresses the object's and the goal's positions
#              (obs_full 4..7 and 36..39) from the image tokens, weight 1
#   privileged-token  the same, and the head's estimate (gradient stopped) enters
#              the prefix as one more token the action expert reads
# SEED 2 is the validation seed: what is chosen here is never chosen on the
# test seed 1, which the README's headline numbers use. Resumable: finished
# runs and evaluations are kept. Writes $OUT/recipe.md and $OUT/eval/*.json.
set -euo pipefail
cd "$(dirname "$0")/.."
U=./target/debug/unimpa
CFG="${CFG:-configs/train/small-recipe.yml}"
GRAPH="${GRAPH:-graphs/deploy/metaworld-baseline.yml}"
DATA="${DATA:-data/mw100}"
OUT="${OUT:-runs/recipe}"
STEPS="${STEPS:-5000}"
EPISODES="${EPISODES:-20}"
SEED="${SEED:-2}"
PARTS="${PARTS:-full no-shift no-ema replan-2 ensemble}"
mkdir -p "$OUT/eval"

train() { # NAME [--set KEY=VALUE ...]
  local name=$1; shift
  if [ ! -e "$OUT/$name/done" ]; then
    $U train --config "$CFG" --data "$DATA" --out "$OUT/$name" --steps "$STEPS" "$@"
    touch "$OUT/$name/done"
  fi
}
evaluate() { # NAME RUN [--set KEY=VALUE ...]
  local name=$1 run=$2; shift 2
  if [ ! -e "$OUT/eval/$name.json" ]; then
    $U eval --graph "$GRAPH" --checkpoint "$run" --episodes "$EPISODES" --seed "$SEED" \
      --json "$OUT/eval/$name.json" "$@"
  fi
}
raw_copy() { # RUN -> RUN-raw: the run without its weight average
  if [ ! -e "$1-raw/checkpoint/model.safetensors" ]; then
    mkdir -p "$1-raw/checkpoint"
    cp "$1/config.yml" "$1/stats.json" "$1-raw/"
    cp "$1/checkpoint/model.safetensors" "$1-raw/checkpoint/"
  fi
}

for part in $PARTS; do
  case $part in
    full) train full; evaluate full "$OUT/full" ;;
    no-shift) train no-shift --set data.augment.shift=0; evaluate no-shift "$OUT/no-shift" ;;
    no-ema) train full; raw_copy "$OUT/full"; evaluate no-ema "$OUT/full-raw" ;;
    replan-2) train full; evaluate replan-2 "$OUT/full" --set REPLAN_STEPS=2 ;;
    ensemble) train full; evaluate ensemble "$OUT/full" --set REPLAN_STEPS=1 --set ENSEMBLE=0.1 ;;
    tok128) train tok128 --set data.augment.shift=0 --set model.vision.image_size=128
      evaluate tok128 "$OUT/tok128" ;;
    stem128) train stem128 --set data.augment.shift=0 --set model.vision.image_size=128 \
        --set 'model.vision.stem=[16, 32]' --set model.vision.patch_size=8
      evaluate stem128 "$OUT/stem128" ;;
    privileged) train privileged --set data.augment.shift=0 --set 'data.privileged.dims=[4, 5, 6, 36, 37, 38]'
      evaluate privileged "$OUT/privileged" ;;
    privileged-token) train privileged-token --set data.augment.shift=0 --set 'data.privileged.dims=[4, 5, 6, 36, 37, 38]' \
        --set model.privileged_token=true
      evaluate privileged-token "$OUT/privileged-token" ;;
    *) echo "unknown part '$part' (expected: full no-shift no-ema replan-2 ensemble tok128 stem128 privileged privileged-token)" >&2; exit 2 ;;
  esac
done

python3 - "$OUT" "$STEPS" "$EPISODES" "$SEED" > "$OUT/recipe.md" <<'PY'
import json, os, sys
out, steps, episodes, seed = sys.argv[1:5]
def load(name):
    p = os.path.join(out, "eval", name + ".json")
    return json.load(open(p)) if os.path.exists(p) else None
full = load("full")
rows = [("random shift (4 px)", "no-shift", "--set data.augment.shift=0"),
        ("EMA of the weights (0.999)", "no-ema", "raw weights of the same run"),
        ("replan every 5 steps (vs 2)", "replan-2", "eval --set REPLAN_STEPS=2"),
        ("no temporal ensembling (vs ENSEMBLE=0.1, replan 1)", "ensemble", "eval --set REPLAN_STEPS=1 --set ENSEMBLE=0.1")]
pct = lambda v: f"{100 * v['average_success']:.1f}% ({100 * v['average_ci95'][0]:.0f}-{100 * v['average_ci95'][1]:.0f})"
print(f"Budget: {steps} steps x 32 samples; closed loop {episodes} episodes x 5 tasks, seed {seed} (validation).\n")
print("| part | on | off | difference | off is |")
print("|---|---:|---:|---:|---|")
for part, name, how in rows:
    off = load(name)
    if full is None or off is None:
        continue
    d = 100 * (full["average_success"] - off["average_success"])
    print(f"| {part} | {pct(full)} | {pct(off)} | {d:+.1f} | {how} |")
print("\nPer task (success %):\n")
names = ["full"] + [r[1] for r in rows] + ["tok128", "stem128", "privileged", "privileged-token"]
first = next((v for v in map(load, names) if v), None)
tasks = sorted(first["tasks"]) if first else []
print("| run | " + " | ".join(tasks) + " | average |")
print("|---|" + "---:|" * (len(tasks) + 1))
for n in names:
    v = load(n)
    if v:
        print(f"| {n} | " + " | ".join(f"{100 * v['tasks'][t]['success_rate']:.0f}" for t in tasks) + f" | {100 * v['average_success']:.1f} |")
PY
cat "$OUT/recipe.md"
