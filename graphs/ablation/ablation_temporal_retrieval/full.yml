# Tab. ablation_temporal_retrieval, "Coarse-to-Fine Temporal (Ours)": Coarse-to-fine retrieval, as the default UniMPA. Nothing changes.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_temporal_retrieval, name: "Coarse-to-Fine Temporal (Ours)", paper: [99.6, 99.8, 98.8, 96.0, 98.6]}
