# Integration test graph: camera views with injected malformed images ->
# vjepa-encoder (the HF parity fixture model) -> back to the source, which
# dumps the features it gets.
nodes:
  - id: source
    path: ../nodes/image_faults.py
    inputs:
      tick: dora/timer/millis/200
      features: {source: encoder/features, queue_size: 100}
    outputs: [image_main, image_wrist]
    env:
      DUMP: features.jsonl

  - id: encoder
    path: ../../target/debug/vjepa-encoder
    inputs:
      image_main: {source: source/image_main, queue_size: 100, queue_policy: backpressure}
      image_wrist: {source: source/image_wrist, queue_size: 100, queue_policy: backpressure}
    outputs: [features]
    env:
      MODEL: ../fixtures/vjepa2/tiny_a_seed1
      VIEWS: 2
      TOKENS: 4
      FEATURE_DIM: 64
      UNIMPA_REJECT_LOG: rejects.jsonl
