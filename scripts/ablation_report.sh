#!/usr/bin/env bash
# The committed small-preset ablation report (results/REPORT.md): the memory and action-prior
# tables, 3 training seeds, 200 stage-2 steps per run, 10 episodes per task, on this 2-core
# machine (~2 h). Seed-major (`--seeds 1`, then 2, then 3; every finished step is kept), so a
# cut-off run still leaves complete tables with fewer seeds. Needs data/demo (docs/training.md).
#
# Seed 0 trains with the composed ops (UNIMPA_FUSED=0): its first rows ran before the fused
# kernels existed, and a seed's rows should share one build. Seeds 1 and 2 train fused.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck disable=SC1091
. .venv/bin/activate
export MUJOCO_GL="${MUJOCO_GL:-egl}"
STEPS="${STEPS:-200}"
ROWS="graphs/ablation/ablation_memory graphs/ablation/ablation_action_prior"
for s in 1 2 3; do
  FUSED=1
  [ "$s" = 1 ] && FUSED=0
  # shellcheck disable=SC2086
  UNIMPA_FUSED=$FUSED ./target/debug/unimpa experiment run $ROWS --preset small --seeds "$s" \
    --train-steps "$STEPS" --episodes 10 --results results
done
./target/debug/unimpa experiment report --results results --out results/REPORT.md
