# Tab. ablation_memory, "w/o Memory": Neither bank: no action prior (plain Gaussian flow source in training and in the loop) and
# the pixel head without retrieved visual memory.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_memory, name: "w/o Memory", paper: [97.0, 97.6, 95.2, 88.0, 94.5]}
  train:
    set: {stage2: {prior: null, lambda_p: 0.0, visual_memory: false}}
  eval:
    remove: [action-prior, memory-writer]
    env: {flow-denoiser: {PRIOR: "off"}}
