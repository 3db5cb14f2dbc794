# Tab. ablation_prediction, "Only Latent Prediction": L_lat alone: no pixel future head loss (lambda_pix 0).
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_prediction, name: "Only Latent Prediction", paper: [97.8, 98.4, 96.2, 88.6, 95.3]}
  train:
    set: {stage2: {lambda_pix: 0.0}}
