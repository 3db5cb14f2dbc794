# Tab. ablation_memory, "w/o Action-Visual Bank": No Action-Visual bank: no action prior in training or in the loop.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_memory, name: "w/o Action-Visual Bank", paper: [99.0, 99.4, 97.2, 92.6, 97.1]}
  train:
    set: {stage2: {prior: null, lambda_p: 0.0}}
  eval:
    remove: [action-prior]
    env: {flow-denoiser: {PRIOR: "off"}}
