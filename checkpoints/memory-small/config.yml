model:
  preset: small
data:
  views:
  - observation.images.corner4
  - observation.images.gripper
  features: null
  holdout_every: 5
train:
  steps: 400
  lanes: 8
  window: 8
  lr: 0.001
  warmup: 50
  final_lr_ratio: 0.1
  weight_decay: 0.01
  clip_grad: 1.0
  seed: 0
  log_every: 20
  save_every: 200
objective:
  target: future
  visual_recon: true
  action_recon: true
  temporal: true
  lambda_a: 1.0
  lambda_ret: 1.0
  lambda_ra: 1.0
  lambda_pair: 0.5
  candidates: all-but-self
