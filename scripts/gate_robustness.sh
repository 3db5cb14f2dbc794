#!/usr/bin/env bash
# Issue M item 5: the trigger gate's firing rate and r_lat at the closed loop's plans under each
# perturbation, next to clean (graphs/deploy/metaworld-future.yml: the pixel-future node runs the
# run's gate; each results row counts gate_plans / gate_open / r_lat_mean). Needs a run with a
# pixel head and a full bank of its memory:
#   bash scripts/unimpa_data.sh data/mw10-dart && bash scripts/gate_robustness.sh
#   CHECKPOINT (default checkpoints/unimpa-small-pix), VISUAL_BANK (default the bank of data/mw10-dart),
#   EPISODES (default 4 per task and kind), SEED (default 2), OUT (default runs/gate).
# Resumable (finished evaluations are kept); prints the table.
set -euo pipefail
cd "$(dirname "$0")/.."
CHECKPOINT="${CHECKPOINT:-checkpoints/unimpa-small-pix}"
VISUAL_BANK="${VISUAL_BANK:-$PWD/data/mw10-dart/features/bank-memory-small.umb}"
EPISODES="${EPISODES:-4}" SEED="${SEED:-2}" OUT="${OUT:-runs/gate}"
mkdir -p "$OUT"
for kind in clean camera lighting background noise robot language; do
  out=$OUT/$kind.json
  [ -e "$out" ] && continue
  p=(); [ "$kind" != clean ] && p=(--perturb "$kind")
  ./target/debug/unimpa eval --graph graphs/deploy/metaworld-future.yml --checkpoint "$CHECKPOINT" \
    --episodes "$EPISODES" --seed "$SEED" "${p[@]}" --set VISUAL_BANK="$VISUAL_BANK" --json "$out.partial"
  mv "$out.partial" "$out"
done
python3 - "$OUT" <<'PY'
import json, os, sys
out = sys.argv[1]
print("| perturbation | success | plans | gate open | gate rate | mean r_lat | prior similarity (mean / p10) |")
print("|---|---:|---:|---:|---:|---:|---:|")
for k in "clean camera lighting background noise robot language".split():
    p = os.path.join(out, f"{k}.json")
    if not os.path.exists(p):
        continue
    v = json.load(open(p))
    eps = v["episodes"]
    plans = sum(e.get("gate_plans", 0) for e in eps)
    opened = sum(e.get("gate_open", 0) for e in eps)
    r = sum(e.get("r_lat_mean", 0) * e.get("gate_plans", 0) for e in eps) / max(plans, 1)
    pr = v.get("prior") or {}
    sim = f"{pr['similarity_mean']:.3f} / {pr['similarity_p10']:.3f}" if "similarity_mean" in pr else ""
    print(f"| {k} | {100 * v['average_success']:.0f}% | {plans} | {opened} | {100 * opened / max(plans, 1):.1f}% | {r:.4f} | {sim} |")
PY
