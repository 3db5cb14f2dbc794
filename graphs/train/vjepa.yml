# V-JEPA self-supervised pretraining of the small V-JEPA 2 encoder as a dataflow:
#   dora run graphs/train/vjepa.yml        (after `cargo build --workspace` and `unimpa data generate --out data/demo`)
# Same steps, same weights as `unimpa train vjepa --config configs/train/vjepa-small.yml --data data/demo --out runs/vjepa-small`.
# The node publishes one JSON metrics line per log step on `metrics`, checkpoints on stop and resumes.
nodes:
  - id: vjepa
    path: ../../target/debug/vjepa-pretrainer
    outputs: [metrics]
    env:
      CONFIG: ../../configs/train/vjepa-small.yml
      DATA: ../../data/demo
      OUT: ../../runs/vjepa-small-graph
      STEPS: ""
