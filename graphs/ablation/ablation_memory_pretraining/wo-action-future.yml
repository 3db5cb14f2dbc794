# Tab. ablation_memory_pretraining, "w/o Action Future Recon.": Stage 1 without the action future reconstruction term.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_memory_pretraining, name: "w/o Action Future Recon.", paper: [98.6, 99.0, 97.2, 92.0, 96.7]}
  memory:
    set: {objective: {action_recon: false}}
