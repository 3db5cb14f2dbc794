# Tab. ablation_memory_pretraining, "Full Pretraining (Ours)": The default stage-1 objective. Nothing changes.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_memory_pretraining, name: "Full Pretraining (Ours)", paper: [99.6, 99.8, 98.8, 96.0, 98.6]}
