# Tab. ablation_prediction, "Persistent + Selective (Ours)": The default UniMPA: persistent L_lat plus gated L_pix. Nothing changes.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_prediction, name: "Persistent + Selective (Ours)", paper: [99.6, 99.8, 98.8, 96.0, 98.6]}
