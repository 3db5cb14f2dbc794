#!/usr/bin/env bash
# The final point of one recipe over several training seeds: trains CONFIG once per
# seed in SEEDS (`--set train.seed=S`, which sets the initial weights, the batch order
# and the augmentation draws; the data is the same), then evaluates each final
# checkpoint in closed loop (5 tasks x EPISODES on held-out seed EVAL_SEED) and prints
# the mean +- std of the averages with each task's mean.
#
#   scripts/train_seeds.sh NAME CONFIG GRAPH
#   e.g. SEEDS="1 2" TRAIN_SET="--set train.steps=15000 ..." \
#        scripts/train_seeds.sh priv configs/train/small-recipe.yml graphs/deploy/metaworld-baseline.yml
#
#   SEEDS (default "0 1 2"), DATA (default data/mw100), EPISODES (default 50),
#   EVAL_SEED (default 1), TRAIN_SET / EVAL_SET (extra arguments of `unimpa train` /
#   `unimpa eval`), EXTRA (more evaluation JSONs of the same recipe to include in the
#   summary, e.g. the one of a run trained before with seed 0), ONLY=train|eval (one
#   phase: run the training of two recipes side by side on the two cores, each with
#   ONLY=train, then evaluate them one after the other).
# Runs go to runs/seeds/NAME-sS, evaluations to runs/seeds/NAME-sS-seedE-N.json and the
# summary to runs/seeds/NAME.json. Rerun to resume: a finished training or
# evaluation is kept, an interrupted training continues from its checkpoint.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -eq 3 ] || { echo "usage: $0 NAME CONFIG GRAPH" >&2; exit 2; }
NAME=$1 CONFIG=$2 GRAPH=$3
U=./target/debug/unimpa
DATA="${DATA:-data/mw100}" EPISODES="${EPISODES:-50}" EVAL_SEED="${EVAL_SEED:-1}"
mkdir -p runs/seeds
evals=()
for s in ${SEEDS:-0 1 2}; do
  run="runs/seeds/$NAME-s$s"
  out="runs/seeds/$NAME-s$s-seed$EVAL_SEED-$EPISODES.json"
  if [ "${ONLY:-}" != eval ] && [ ! -e "$run/done" ]; then
    echo "== training $run (log $run.train.log)"
    # shellcheck disable=SC2086
    $U train --config "$CONFIG" --data "$DATA" --out "$run" --set "train.seed=$s" ${TRAIN_SET:-} \
      > "$run.train.log" 2>&1 || { echo "training failed: see $run.train.log" >&2; exit 1; }
    touch "$run/done"
  fi
  [ "${ONLY:-}" = train ] && continue
  if [ ! -e "$out" ]; then
    echo "== evaluating $run on seed $EVAL_SEED, $EPISODES episodes per task"
    # shellcheck disable=SC2086
    $U eval --graph "$GRAPH" --checkpoint "$run" --episodes "$EPISODES" --seed "$EVAL_SEED" \
      --json "$out.partial" ${EVAL_SET:-}
    mv "$out.partial" "$out"
  fi
  evals+=("$out")
done
[ "${ONLY:-}" = train ] && exit 0
# shellcheck disable=SC2086
python3 - "runs/seeds/$NAME.json" "${evals[@]}" ${EXTRA:-} <<'PY'
import json, statistics, sys
out, paths = sys.argv[1], sys.argv[2:]
runs = [json.load(open(p)) for p in paths]
avg = [100 * r["average_success"] for r in runs]
tasks = sorted(runs[0]["tasks"])
per = {t: [100 * r["tasks"][t]["success_rate"] for r in runs] for t in tasks}
sd = lambda xs: statistics.stdev(xs) if len(xs) > 1 else 0.0
summary = {"evaluations": paths, "averages": avg, "mean": statistics.mean(avg), "std": sd(avg),
           "tasks": {t: {"mean": statistics.mean(v), "std": sd(v), "values": v} for t, v in per.items()}}
json.dump(summary, open(out, "w"), indent=1)
print(f"| {len(runs)} training seeds | " + " | ".join(tasks) + " | average |")
print("|---|" + "---:|" * (len(tasks) + 1))
for p, r in zip(paths, runs):
    print(f"| {p} | " + " | ".join(f"{100 * r['tasks'][t]['success_rate']:.0f}" for t in tasks)
          + f" | {100 * r['average_success']:.1f}% |")
print("| mean +- std | " + " | ".join(f"{statistics.mean(per[t]):.0f} +- {sd(per[t]):.0f}" for t in tasks)
      + f" | **{summary['mean']:.1f} +- {summary['std']:.1f}%** |")
print(f"summary: {out}")
PY
