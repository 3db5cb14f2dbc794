# Tab. ablation_memory_pretraining, "w/o Pairing Objective": Stage 1 without the cross-stream pairing objective (lambda_pair 0).
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_memory_pretraining, name: "w/o Pairing Objective", paper: [98.8, 99.0, 97.6, 92.8, 97.1]}
  memory:
    set: {objective: {lambda_pair: 0.0}}
