# Tab. ablation_trigger, "Action-only Gate": The gate reads only the chunk's motion evidence.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_trigger, name: "Action-only Gate", paper: [98.8, 99.0, 97.4, 92.8, 97.0]}
  train:
    set: {stage2: {gate: {variant: action-only}}}
