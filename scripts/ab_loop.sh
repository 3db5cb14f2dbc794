#!/usr/bin/env bash
# The same closed loop with two builds of the node binaries, interleaved (old, new, new, old):
# OLD_BIN is a directory holding the old build's node binaries (copied from target/debug
# before rebuilding); the new build is target/debug. Prints wall time, steps and success per run.
#   mkdir /tmp/old-bin && cp target/debug/{vlm-prefix,flow-denoiser,chunk-broker,safety-envelope,world-expert,action-prior,memory-writer} /tmp/old-bin/
#   (change and rebuild)  OLD_BIN=/tmp/old-bin scripts/ab_loop.sh
# GRAPH (metaworld.yml), CHECKPOINT (checkpoints/unimpa-mw-reach300-dart), EPISODES (6 per task),
# SEED (2), OUT (runs/ab-loop).
set -euo pipefail
cd "$(dirname "$0")/.."
: "${OLD_BIN:?set OLD_BIN to the directory of the old node binaries}"
GRAPH="${GRAPH:-graphs/deploy/metaworld.yml}"
CHECKPOINT="${CHECKPOINT:-checkpoints/unimpa-mw-reach300-dart}"
EPISODES="${EPISODES:-6}" SEED="${SEED:-2}" OUT="${OUT:-runs/ab-loop}"
mkdir -p "$OUT"
old="$(dirname "$GRAPH")/.ab-old-$(basename "$GRAPH")"
sed "s#\.\./\.\./target/debug/#$OLD_BIN/#" "$GRAPH" > "$old"
trap 'rm -f "$old"' EXIT
for r in old-1 new-1 new-2 old-2; do
  g="$GRAPH"; [ "${r%-*}" = old ] && g="$old"
  ./target/debug/unimpa eval --graph "$g" --checkpoint "$CHECKPOINT" --episodes "$EPISODES" --seed "$SEED" --json "$OUT/$r.json" > "$OUT/$r.log" 2>&1
  python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print(sys.argv[2], round(d['wall_s'], 1), 's', sum(e['steps'] for e in d['episodes']), 'steps', d['average_success'])" "$OUT/$r.json" "$r"
done
