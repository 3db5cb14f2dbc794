model:
  preset: unimpa-small
  vision:
    image_size: 64
    patch_size: 16
    width: 96
    depth: 2
    mlp_dim: 192
    num_heads: 4
    layer_norm_eps: 1e-6
  backbone:
    width: 128
    depth: 4
    mlp_dim: 256
    num_heads: 4
    num_kv_heads: 1
    head_dim: 32
    rms_eps: 1e-6
  action_expert:
    width: 64
    depth: 4
    mlp_dim: 128
    num_heads: 4
    num_kv_heads: 1
    head_dim: 32
    rms_eps: 1e-6
  views: 2
  vocab_size: 1024
  max_text_tokens: 12
  state_dim: 4
  action_dim: 4
  chunk: 10
  state_encoding: suffix_token
  state_bins: 256
  time_conditioning: ada_rms
  denoise_steps: 10
  rope_theta: 10000.0
  world:
    expert:
      width: 64
      depth: 4
      mlp_dim: 128
      num_heads: 4
      num_kv_heads: 1
      head_dim: 32
      rms_eps: 1e-6
    tokens: 16
    latent_views: 2
    latent_tokens: 16
    latent_dim: 128
    pixel:
      world_width: 64
      world_tokens: 16
      memory_dim: 64
      width: 64
      layers: 2
      heads: 4
      image_size: 64
      patch_size: 8
data:
  views:
  - observation.images.corner4
  - observation.images.gripper
  state: observation.state
  action: action
  norm: mean_std
train:
  steps: 6000
  batch_size: 32
  lr: 0.0005
  warmup: 200
  final_lr_ratio: 0.05
  beta1: 0.9
  beta2: 0.95
  weight_decay: 0.0001
  grad_clip: 1.0
  seed: 0
  log_every: 20
  checkpoint_every: 500
stage2:
  lambda_lat: 1.0
  horizon: 5
  features: null
  prior: data/demo/features/prior-memory-small.safetensors
  lambda_p: 1.0
  lambda_pix: 1.0
  memory: checkpoints/memory-small
  bank: checkpoints/memory-small/bank.umb
  gate:
    variant: latent-action
    thresholds:
      eta_lat: 0.059
      eta_p: 1.43
      eta_r: 0.8
      eta_g: 0.5
      eta_q: 0.0
