# Test-sized run: exercises the whole training path in seconds (CI).
model:
  preset: tiny
data:
  views: [observation.images.corner4, observation.images.gripper]
train:
  steps: 20
  batch_size: 4
  lr: 1.0e-3
  warmup: 5
  seed: 0
  log_every: 5
  checkpoint_every: 10
