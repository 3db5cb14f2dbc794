# Tab. ablation_action_prior, "NN Action Copy": No policy: the action history queries the Action-Visual bank and the nearest entry's stored
# chunk is executed (the action prior drives the broker; no denoiser, no training).
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_action_prior, name: "NN Action Copy", paper: [94.6, 96.2, 91.8, 82.4, 91.3]}
  train: null
  eval:
    remove: [vlm-prefix, world-expert, flow-denoiser, memory-writer]
    env: {action-prior: {VARIANT: nn-copy}}
    inputs: {broker: {action_chunk: action-prior/action_chunk}}
