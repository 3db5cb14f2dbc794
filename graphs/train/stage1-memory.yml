# Stage 1 of UniMPA, bidirectional memory pretraining, as a dataflow:
#   dora run graphs/train/stage1-memory.yml   (after `cargo build --workspace`, `unimpa data generate --out data/demo`
#                                              and `unimpa vjepa cache --model checkpoints/vjepa-small/model --data data/demo`)
# Same steps, same weights as `unimpa train memory --config configs/train/memory-small.yml --data data/demo --out runs/memory-small-graph`.
# The node publishes one JSON metrics line per log step on `metrics`, checkpoints on stop, resumes,
# and builds the bank of the training episodes into BANK (leave empty to skip).
nodes:
  - id: memory
    path: ../../target/debug/memory-trainer
    outputs: [metrics]
    env:
      CONFIG: ../../configs/train/memory-small.yml
      DATA: ../../data/demo
      OUT: ../../runs/memory-small-graph
      BANK: ../../runs/memory-small-graph/bank.umb
      STEPS: ""
