# V-JEPA self-supervised pretraining of the `small` V-JEPA 2 encoder on the
# built-in dataset's frames (both cameras):
#   unimpa train vjepa --config configs/train/vjepa-small.yml --data data/demo --out runs/vjepa-small
# The frozen encoder is written to <out>/model (HF format: config.json + model.safetensors).
model:
  preset: small            # 64 px crops, 8 px patches (64 tokens), 128 wide, 4 layers; predictor 64 x 2
data:
  views: [observation.images.corner4, observation.images.gripper]
  max_gap: 4               # clip = frames t and t+gap, gap in 0..=4 (0: a still image)
train:
  steps: 1500
  batch: 32
  lr: 5.0e-4
  warmup: 100
  final_lr_ratio: 0.05
  weight_decay: 0.04
  clip_grad: 1.0
  ema: [0.996, 1.0]
  min_context: 4
  # VJ-VCR's variance term (0 = the plain V-JEPA loss): on 3131 frames the plain
  # loss let every image of a view map to nearly the same features (see README)
  variance_weight: 1.0
  variance_target: 0.5
  seed: 0
  log_every: 10
  save_every: 250
masks:                     # V-JEPA's two families: short-range and long-range blocks
  - {blocks: 8, scale: 0.15}
  - {blocks: 2, scale: 0.7}
