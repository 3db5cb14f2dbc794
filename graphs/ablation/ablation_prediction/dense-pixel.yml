# Tab. ablation_prediction, "Dense Pixel Prediction": L_pix on every frame: the trigger gate always open.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_prediction, name: "Dense Pixel Prediction", paper: [99.0, 99.2, 97.6, 93.4, 97.3]}
  train:
    set: {stage2: {gate: {variant: dense}}}
