# UniMPA stage 2 as a dataflow: dataset-loader -> policy-trainer, like train/baseline.yml; the
# config's `stage2` section turns on L_lat (V-JEPA feature cache), the prior-biased source and L_pix
# (the pixel head's memory from stage2.memory / stage2.bank), so only CONFIG and OUT differ.
#   dora run graphs/train/stage2.yml   (after the steps listed in configs/train/unimpa-small-pix.yml)
# Same batches, same weights as `unimpa train --config configs/train/unimpa-small-pix.yml --data data/demo`.
nodes:
  - id: loader
    path: ../../target/debug/dataset-loader
    inputs:
      request: trainer/request
    outputs: [batch]
    env:
      CONFIG: ../../configs/train/unimpa-small-pix.yml
      DATA: ../../data/demo

  - id: trainer
    path: ../../target/debug/policy-trainer
    inputs:
      batch: {source: loader/batch, queue_size: 4}
    outputs: [request]
    env:
      CONFIG: ../../configs/train/unimpa-small-pix.yml
      DATA: ../../data/demo
      OUT: ../../runs/unimpa-small-pix-graph
      STEPS: ""
      PREFETCH: 2
