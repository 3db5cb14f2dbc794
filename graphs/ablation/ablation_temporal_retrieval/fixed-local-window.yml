# Tab. ablation_temporal_retrieval, "Fixed Local Window": Retrieval in a fixed window of 8 steps around the query's time instead of coarse-to-fine.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_temporal_retrieval, name: "Fixed Local Window", paper: [98.6, 98.8, 97.2, 92.2, 96.7]}
  retrieval: local:8
