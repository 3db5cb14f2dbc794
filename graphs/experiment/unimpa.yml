# The default UniMPA experiment: the "(Ours)" row of every ablation table. Stage-1 memory ->
# bank -> per-frame priors -> stage-2 training (train/stage2.yml with its config) -> closed loop
# in Meta-World (deploy/metaworld.yml). Each file in ablation/<table>/ extends this one and states
# only what its row changes; `unimpa experiment run` executes them, `unimpa experiment report`
# makes the tables (docs/ablations.md).
experiment:
  row: {table: default, name: UniMPA (full)}
  memory:
    config: ../../configs/train/memory-small.yml
    run: ../../checkpoints/memory-small        # the shipped stage-1 run, used when a row leaves stage 1 alone
  train:
    graph: ../train/stage2.yml
    config: ../../configs/train/unimpa-small-pix.yml
  eval:
    graph: ../deploy/metaworld.yml
  retrieval: coarse-to-fine
  presets:
    small:
      data: ../../data/demo                    # `bash scripts/demo.sh` / docs/training.md make it
      vjepa: ../../checkpoints/vjepa-small/model
    tiny:                                      # seconds per row: CI runs rows end to end with it
      generate: {tasks: reach, episodes_per_task: 2, image_size: 32, max_steps: 60}
      vjepa: ../../tests/fixtures/vjepa2/tiny_a_seed1
      vjepa_tokens: 4
      memory:
        model: {preset: tiny, feature_dim: 64, chunk: 4, history: 10}
        data: {holdout_every: 0}
        train: {steps: 6, lanes: 2, window: 4, warmup: 0, log_every: 2, save_every: 3}
      train:
        model: {preset: unimpa-tiny, world: {pixel: {world_width: 24, world_tokens: 4, memory_dim: 16, width: 16, layers: 1, heads: 2, image_size: 16, patch_size: 4}}}
        train: {steps: 2, batch_size: 2, warmup: 0, log_every: 1, checkpoint_every: 2}
        stage2: {horizon: 2}
      eval: {tasks: reach, max_steps: 12}
