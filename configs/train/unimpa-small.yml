# UniMPA stage 2 at the `small` preset: the baseline's data, schedule and steps (configs/train/small.yml)
# plus the World Expert (16 transition queries), L_lat on the vjepa-small features of t + 5 and the
# memory's per-frame priors as the flow source bias. Before it:
#   unimpa vjepa cache --model checkpoints/vjepa-small/model --data data/demo
#   unimpa memory bank --run checkpoints/memory-small --data data/demo --out checkpoints/memory-small/bank.umb
#   unimpa memory priors --run checkpoints/memory-small --bank checkpoints/memory-small/bank.umb --data data/demo --out data/demo/features/prior-memory-small.safetensors
#   unimpa train --config configs/train/unimpa-small.yml --data data/demo --out runs/unimpa-small
model:
  preset: unimpa-small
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
stage2:
  lambda_lat: 1.0        # paper: 1.0 on LIBERO-like data
  horizon: 5             # Delta = 5 frames (the memory's horizon)
  prior: data/demo/features/prior-memory-small.safetensors
  lambda_p: 1.0
