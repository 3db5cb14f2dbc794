# Tab. ablation_memory_pretraining, "Current-State Reconstruction": Stage 1 reconstructs the current frame and the executed history instead of the future.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_memory_pretraining, name: "Current-State Reconstruction", paper: [98.2, 98.6, 96.6, 90.8, 96.1]}
  memory:
    set: {objective: {target: current}}
