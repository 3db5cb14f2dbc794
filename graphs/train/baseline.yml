# Train the pi0.5-style baseline as a dataflow: dataset-loader -> policy-trainer.
#   dora run graphs/train/baseline.yml        (after `cargo build --workspace` and `unimpa data generate --out data/demo`)
# Same batches, same weights as `unimpa train --config configs/train/small.yml --data data/demo --out runs/small`.
# The trainer pulls batches by index (PREFETCH in flight) and exits after the last step.
nodes:
  - id: loader
    path: ../../target/debug/dataset-loader
    inputs:
      request: trainer/request
    outputs: [batch]
    env:
      CONFIG: ../../configs/train/small.yml
      DATA: ../../data/demo

  - id: trainer
    path: ../../target/debug/policy-trainer
    inputs:
      batch: {source: loader/batch, queue_size: 4}
    outputs: [request]
    env:
      CONFIG: ../../configs/train/small.yml
      DATA: ../../data/demo
      OUT: ../../runs/small-graph
      STEPS: ""
      PREFETCH: 2
