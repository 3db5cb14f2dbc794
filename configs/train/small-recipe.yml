# The policy-quality recipe (issue H) on the pi0.5-style baseline, `small` preset:
# configs/train/small.yml plus DrQ random-shift augmentation of every view and an
# exponential moving average of the weights (what evaluation and the shipped
# checkpoint load). Each part is measured on and off by scripts/recipe.sh.
#   unimpa data generate --episodes-per-task 100 --out data/mw100
#   unimpa train --config configs/train/small-recipe.yml --data data/mw100 --out runs/small-recipe
# `--set data.episodes_per_task=10` trains on the first 10 demonstrations of each task.
model:
  preset: small
data:
  views: [observation.images.corner4, observation.images.gripper]
  state: observation.state
  action: action
  norm: mean_std
  # Pixels at the model's 64 px (DrQ: 4 at 84 px). Measured at this budget it costs 10 points
  # (32% vs 42% without, seed 2; docs/policy-quality.md): kept here so that table's runs are
  # reproducible from this file; train the better recipe with --set data.augment.shift=0.
  augment: {shift: 4}
train:
  steps: 5000
  batch_size: 32
  lr: 5.0e-4
  warmup: 200
  final_lr_ratio: 0.05
  weight_decay: 1.0e-4
  grad_clip: 1.0
  seed: 0
  log_every: 20
  checkpoint_every: 500
  ema: 0.999
