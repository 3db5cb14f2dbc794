#!/usr/bin/env bash
# What UniMPA's stage 2 needs of a dataset before it trains on it, with the shipped
# stage-1 models (checkpoints/vjepa-small, checkpoints/memory-small): the V-JEPA
# feature cache, the stage-1 memory bank of the dataset's training episodes, the
# per-frame action priors (own episode left out of each retrieval) and the
# deployment bank (action side only). Each step is skipped when its output exists.
#
#   scripts/unimpa_data.sh DATA      e.g. scripts/unimpa_data.sh data/mw100
#
# Then train, e.g.
#   unimpa train --config configs/train/unimpa-small-pix.yml --data data/mw100 --out runs/x \
#     --set stage2.bank=data/mw100/features/bank-memory-small.umb \
#     --set stage2.prior=data/mw100/features/prior-memory-small.safetensors
# and evaluate with --set BANK=data/mw100/features/deploy-bank-memory-small.umb (absolute path).
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -eq 1 ] || { echo "usage: $0 DATA" >&2; exit 2; }
D=$1
U=./target/debug/unimpa
MEM=checkpoints/memory-small
F="$D/features"
T0=$SECONDS
step() { echo "== $1 ($((SECONDS - T0)) s so far)"; }
step "V-JEPA feature cache of $D (resumable)"
$U vjepa cache --model checkpoints/vjepa-small/model --data "$D"
if [ ! -e "$F/bank-memory-small.umb" ]; then
  step "stage-1 memory bank"
  $U memory bank --run "$MEM" --data "$D" --out "$F/bank-memory-small.umb.partial"
  mv "$F/bank-memory-small.umb.partial" "$F/bank-memory-small.umb"
fi
if [ ! -e "$F/prior-memory-small.safetensors" ]; then
  step "per-frame action priors"
  $U memory priors --run "$MEM" --bank "$F/bank-memory-small.umb" --data "$D" --out "$F/prior-memory-small.safetensors.partial"
  mv "$F/prior-memory-small.safetensors.partial" "$F/prior-memory-small.safetensors"
fi
if [ ! -e "$F/deploy-bank-memory-small.umb" ]; then
  step "deployment bank"
  $U memory deploy-bank --bank "$F/bank-memory-small.umb" --out "$F/deploy-bank-memory-small.umb"
fi
step "done"
ls -la "$F"
