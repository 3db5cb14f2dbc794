# The pi0.5-style baseline every table is read against: no World Expert, no memory, no prior.
# Trained with train/baseline.yml's config, evaluated with deploy/metaworld-baseline.yml.
experiment:
  extends: ../experiment/unimpa.yml
  row: {table: baseline, name: pi0.5-style baseline}
  train:
    graph: ../train/baseline.yml
    config: ../../configs/train/small.yml
  eval:
    graph: ../deploy/metaworld-baseline.yml
  presets:
    tiny:
      train:
        model: {preset: tiny, world: null}
        stage2: null
