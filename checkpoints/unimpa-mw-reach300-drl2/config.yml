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
  privileged_dim: 6
data:
  views:
  - observation.images.corner4
  - observation.images.gripper
  state: observation.state
  action: action
  norm: mean_std
  augment:
    shift: 0
    color:
      brightness: 0.4
      contrast: 0.3
      saturation: 0.3
      hue: 0.05
      noise: 8.0
    language:
      paraphrases: configs/train/paraphrases-mt5.yml
      p: 0.5
      word_dropout: 0.1
  privileged:
    feature: observation.environment_state
    dims:
    - 4
    - 5
    - 6
    - 36
    - 37
    - 38
    weight: 1.0
train:
  steps: 22000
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
  ema: 0.999
stage2:
  lambda_lat: 0.0
  horizon: 5
  features: null
  prior: null
  lambda_p: 0.0
  lambda_pix: 0.0
  bank: data/mw-reach300-dr2/features/bank-memory-small.umb
