# Tab. ablation_prediction, "Only Pixel Prediction": L_pix alone: no latent future loss (lambda_lat 0).
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_prediction, name: "Only Pixel Prediction", paper: [98.8, 99.0, 97.2, 92.6, 96.9]}
  train:
    set: {stage2: {lambda_lat: 0.0}}
