# Full UniMPA stage 2 at the `small` preset: configs/train/unimpa-small.yml plus the
# memory-grounded pixel future head and L_pix (paper: L_act + lambda_lat L_lat + lambda_pix L_pix):
# h_pix(Up(Z_tr), Pi_v(u_bar_v)) predicts the corner4 frame at t + 5 as 8x8 patches of 64x64
# (the memory's resolution), u_bar_v retrieved from the stage-1 bank with g_v(F_hat) (own
# episode left out), and L_pix counts only on frames the trigger gate opens (thresholds: the
# data's 90th percentiles, `unimpa gate stats --data data/demo`; docs/world-expert.md, "Trigger gate").
# Before it, the steps of unimpa-small.yml (feature cache, bank, priors), then:
#   unimpa train --config configs/train/unimpa-small-pix.yml --data data/demo --out runs/unimpa-small-pix
model:
  preset: unimpa-small
  world:
    pixel: {world_width: 64, world_tokens: 16, memory_dim: 64, width: 64, layers: 2, heads: 4, image_size: 64, patch_size: 8}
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
  lambda_lat: 1.0
  horizon: 5
  prior: data/demo/features/prior-memory-small.safetensors
  lambda_p: 1.0
  lambda_pix: 1.0          # paper Supp. training table: 1.0
  memory: checkpoints/memory-small
  bank: checkpoints/memory-small/bank.umb
  gate:
    variant: latent-action
    thresholds: {eta_lat: 0.059, eta_p: 1.43, eta_r: 0.8, eta_g: 0.5}
