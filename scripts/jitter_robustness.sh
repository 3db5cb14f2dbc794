#!/usr/bin/env bash
# Issue M item 3: colour jitter in training, on and off, under the appearance perturbations.
# Two runs of the baseline recipe (configs/train/small-recipe.yml without the shift, EMA, 5000
# steps x 32 on data/mw100), one with `data.augment.color` (brightness 0.4, contrast 0.3,
# saturation 0.3, hue 0.05, pixel noise up to 8/255; seeded, in the loader), then
# scripts/robustness.sh on both (validation seed 2, 20 episodes per task and kind).
# Resumable; writes runs/robust-jitter/robustness.md.
set -euo pipefail
cd "$(dirname "$0")/.."
U=./target/debug/unimpa
DATA="${DATA:-data/mw100}"
OUT="${OUT:-runs/robust-jitter}"
mkdir -p "$OUT"
COLOR='data.augment.color={brightness: 0.4, contrast: 0.3, saturation: 0.3, hue: 0.05, noise: 8}'
train() { # NAME [--set ...]
  local name=$1; shift
  if [ ! -e "$OUT/$name/done" ]; then
    $U train --config configs/train/small-recipe.yml --data "$DATA" --out "$OUT/$name" \
      --set data.augment.shift=0 "$@" > "$OUT/$name.train.log" 2>&1
    touch "$OUT/$name/done"
  fi
}
train jitter --set "$COLOR"
train plain
POLICIES="jitter=graphs/deploy/metaworld-baseline.yml:$OUT/jitter plain=graphs/deploy/metaworld-baseline.yml:$OUT/plain" \
  KINDS="${KINDS:-clean lighting background}" SEED="${SEED:-2}" OUT="$OUT/eval" bash scripts/robustness.sh
