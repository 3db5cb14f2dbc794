# Tab. ablation_action_prior, "Prototype-Biased Flow (Ours)": The flow starts from eps + lambda_p * P_a, as the default UniMPA. Nothing changes.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_action_prior, name: "Prototype-Biased Flow (Ours)", paper: [99.6, 99.8, 98.8, 96.0, 98.6]}
