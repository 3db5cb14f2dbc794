# Tab. ablation_temporal_retrieval, "w/o Temporal Modeling": Memory values without the Mamba state carried along the episode, and retrieval over the
# whole bank at once.
experiment:
  extends: ../../experiment/unimpa.yml
  row: {table: ablation_temporal_retrieval, name: "w/o Temporal Modeling", paper: [98.4, 98.8, 96.4, 90.0, 95.9]}
  memory:
    set: {objective: {temporal: false}}
  bank: {no_temporal: true}
  retrieval: global
