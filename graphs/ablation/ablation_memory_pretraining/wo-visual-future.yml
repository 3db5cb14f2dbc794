# Tab. ablation_memory_pretraining, "w/o Visual Future Recon.": Stage 1 without the visual future reconstruction term.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_memory_pretraining, name: "w/o Visual Future Recon.", paper: [98.4, 98.8, 96.8, 91.4, 96.4]}
  memory:
    set: {objective: {visual_recon: false}}
