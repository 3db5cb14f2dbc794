#!/usr/bin/env bash
# Issue M item 2: closed-loop success under each perturbation of the sim
# (nodes/metaworld-sim/perturb.py) against clean, per task, for one or more
# policies. One `unimpa eval --perturb KIND` per (policy, kind); resumable
# (finished evaluations are kept). Writes $OUT/robustness.md.
#
#   scripts/robustness.sh                       # the shipped baseline and UniMPA
#   POLICIES="baseline=graphs/deploy/metaworld-baseline.yml:checkpoints/small" scripts/robustness.sh
#
#   EPISODES (default 20 per task and kind), SEED (default 1), STRENGTH (default 1),
#   KINDS (default: clean camera lighting background noise robot language), OUT (runs/robustness),
#   EVAL_ARGS (more `unimpa eval` arguments for every run, e.g. "--set BANK=$PWD/data/mw100/features/deploy-bank-memory-small.umb")
# Graphs with an action-prior node also get the retrieval's best-match similarity per
# perturbation (the eval JSON's `prior`; issue M item 5).
set -euo pipefail
cd "$(dirname "$0")/.."
U=./target/debug/unimpa
POLICIES="${POLICIES:-baseline=graphs/deploy/metaworld-baseline.yml:checkpoints/small unimpa=graphs/deploy/metaworld.yml:checkpoints/unimpa-small-pix}"
KINDS="${KINDS:-clean camera lighting background noise robot language}"
EPISODES="${EPISODES:-20}"
SEED="${SEED:-1}"
STRENGTH="${STRENGTH:-1}"
OUT="${OUT:-runs/robustness}"
mkdir -p "$OUT"
for p in $POLICIES; do
  name=${p%%=*} rest=${p#*=}
  graph=${rest%%:*} ckpt=${rest#*:}
  for kind in $KINDS; do
    json="$OUT/$name-$kind.json"
    [ -e "$json" ] && continue
    perturb=()
    [ "$kind" != clean ] && perturb=(--perturb "$kind" --perturb-strength "$STRENGTH")
    # shellcheck disable=SC2086 # EVAL_ARGS is a list of words
    $U eval --graph "$graph" --checkpoint "$ckpt" --episodes "$EPISODES" --seed "$SEED" "${perturb[@]}" ${EVAL_ARGS:-} --json "$json"
  done
done
python3 - "$OUT" "$EPISODES" "$SEED" "$STRENGTH" "$POLICIES" "$KINDS" > "$OUT/robustness.md" <<'PY'
import json, os, sys
out, episodes, seed, strength, policies, kinds = sys.argv[1:7]
names = [p.split("=", 1)[0] for p in policies.split()]
kinds = kinds.split()
load = lambda n, k: json.load(open(p)) if os.path.exists(p := os.path.join(out, f"{n}-{k}.json")) else None
print(f"{episodes} episodes per task and perturbation, seed {seed}, strength {strength}; "
      "success % with the Wilson 95% interval of the average; drop = clean - perturbed.\n")
for n in names:
    clean = load(n, "clean")
    tasks = sorted(clean["tasks"]) if clean else []
    print(f"### {n}\n")
    mem = bool(clean and clean.get("prior"))
    print("| perturbation | " + " | ".join(tasks) + " | average (95%) | drop |" + (" prior similarity (mean / p10) |" if mem else ""))
    print("|---|" + "---:|" * (len(tasks) + 2 + mem))
    for k in kinds:
        v = load(n, k)
        if not v:
            continue
        a, ci = 100 * v["average_success"], v["average_ci95"]
        drop = "" if k == "clean" or not clean else f"{100 * clean['average_success'] - a:+.1f}"
        cells = " | ".join(f"{100 * v['tasks'][t]['success_rate']:.0f}" for t in tasks)
        sim = ""
        if mem:
            p = v.get("prior") or {}
            sim = f" {p['similarity_mean']:.3f} / {p['similarity_p10']:.3f} |" if "similarity_mean" in p else " |"
        print(f"| {k} | {cells} | {a:.1f} ({100 * ci[0]:.0f}-{100 * ci[1]:.0f}) | {drop} |{sim}")
    print()
PY
cat "$OUT/robustness.md"
