# Stage-1 memory pretraining WITHOUT retrieval simulation (lambda_ret = 0): the comparison bank for the
# L_ret check of issue 5; otherwise identical to memory-small.yml.
#   unimpa train memory --config configs/train/memory-small-noret.yml --data data/demo --out runs/memory-small-noret --bank runs/memory-small-noret/bank.umb
# Needs the V-JEPA feature cache of the dataset (`unimpa vjepa cache --model checkpoints/vjepa-small/model --data data/demo`).
# Objective switches for the ablation rows are under `objective` (see model/src/memory.rs, `Objective`).
model:
  preset: small          # d_m 64, 64 px views in 8 px patches (64 temporal tokens), 2-layer Mamba state 16, tau 0.1
data:
  views: [observation.images.corner4, observation.images.gripper]
  holdout_every: 5       # episodes 4, 9, 14, ... are held out of training and of the bank
train:
  steps: 400              # ~10 epochs of the 40 training episodes (paper: 10 epochs)
  lanes: 8               # sequences per batch
  window: 8              # TBPTT over 8 steps (paper)
  lr: 1.0e-3
  warmup: 50
  final_lr_ratio: 0.1
  weight_decay: 0.01
  clip_grad: 1.0
  seed: 0
  log_every: 20
  save_every: 200
objective:
  lambda_ret: 0.0        # <- the only difference from memory-small.yml
  lambda_pair: 0.5
