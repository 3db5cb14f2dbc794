# Tab. ablation_trigger, "Latent-only Gate": The gate reads only the latent transition score.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_trigger, name: "Latent-only Gate", paper: [99.0, 99.2, 97.8, 93.6, 97.4]}
  train:
    set: {stage2: {gate: {variant: latent-only}}}
