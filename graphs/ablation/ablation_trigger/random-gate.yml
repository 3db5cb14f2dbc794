# Tab. ablation_trigger, "Random Gate": The gate fires at random, as often as the default gate does on this data (22.5% of frames).
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_trigger, name: "Random Gate", paper: [98.0, 98.6, 96.2, 91.2, 96.0]}
  train:
    set: {stage2: {gate: {variant: !random {rate: 0.225}}}}
