# Tab. ablation_memory, "w/o Visual-Action Bank": No Visual-Action bank: the pixel head's memory input u_bar_v is zero (nothing retrieved).
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_memory, name: "w/o Visual-Action Bank", paper: [98.8, 99.0, 96.6, 91.4, 96.5]}
  train:
    set: {stage2: {visual_memory: false}}
