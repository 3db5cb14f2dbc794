# Tab. ablation_memory, "Bidirectional Banks (Ours)": Both banks, as the default UniMPA. Nothing changes.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_memory, name: "Bidirectional Banks (Ours)", paper: [99.6, 99.8, 98.8, 96.0, 98.6]}
