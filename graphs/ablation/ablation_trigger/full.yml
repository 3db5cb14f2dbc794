# Tab. ablation_trigger, "Latent + Action Gate (Ours)": The default UniMPA gate (latent and action evidence). Nothing changes.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_trigger, name: "Latent + Action Gate (Ours)", paper: [99.6, 99.8, 98.8, 96.0, 98.6]}
