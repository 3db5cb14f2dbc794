model:
  preset: small
data:
  views:
  - observation.images.corner4
  - observation.images.gripper
  max_gap: 4
train:
  steps: 1500
  batch: 32
  lr: 0.0005
  warmup: 100
  final_lr_ratio: 0.05
  weight_decay: 0.04
  clip_grad: 1.0
  ema:
  - 0.996
  - 1.0
  min_context: 4
  variance_weight: 1.0
  variance_target: 0.5
  seed: 0
  log_every: 10
  save_every: 250
masks:
- blocks: 8
  scale: 0.15
  aspect:
  - 0.75
  - 1.5
- blocks: 2
  scale: 0.7
  aspect:
  - 0.75
  - 1.5
