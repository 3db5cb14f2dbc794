# The CPU demo policy: pi0.5-style baseline, `small` preset, on the default
# 5-task Meta-World dataset (unimpa data generate). ~45 min on 2 cores.
#   unimpa train --config configs/train/small.yml --data data/demo --out runs/small
model:
  preset: small
data:
  views: [observation.images.corner4, observation.images.gripper]
  state: observation.state
  action: action
  norm: mean_std
train:
  steps: 6000
  batch_size: 32
  lr: 5.0e-4
  warmup: 200
  final_lr_ratio: 0.05
  weight_decay: 1.0e-4
  grad_clip: 1.0
  seed: 0
  log_every: 20
  checkpoint_every: 500
