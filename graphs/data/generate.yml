# Scripted-expert demonstrations in Meta-World, recorded as a LeRobot v3.0 dataset.
#   unimpa data generate --tasks reach,push --episodes-per-task 10 --out data/demo
# (or `dora run graphs/data/generate.yml` after `cargo build --workspace`; then OUT below is used)
nodes:
  - id: sim
    path: ../../nodes/metaworld-sim/metaworld_sim.py
    inputs:
      action: expert/action
    outputs: [image_corner4, image_gripper, state, obs_full, instruction, episode]
    output_types:
      image_corner4: std/core/v1/UInt8
      image_gripper: std/core/v1/UInt8
      state: std/core/v1/Float32
      obs_full: std/core/v1/Float32
      instruction: std/core/v1/String
      episode: std/core/v1/String
    env:
      TASKS: reach,push,pick-place,drawer-open,button-press-topdown
      EPISODES_PER_TASK: 10
      SEED: 0
      ACTION_NOISE: 0      # std of noise on the executed x/y/z action (DART-style; the recorder keeps the clean one)
      ACTION_NOISE_HOLD: 10 # steps each noise draw is held
      ACTION_NOISE_TASKS: "" # the tasks that get it (empty: all)
      PERTURB: ""          # domain randomisation of the scene (unimpa data generate --randomize)
      PERTURB_STRENGTH: 1
      PERTURB_SEED: 1000   # not 0, the robustness evaluations' seed
      MAX_STEPS: 200
      IMAGE_SIZE: 128
      RESULTS: ""
      SHARD: 0/1         # i/n: run the episodes e with e % n == i (unimpa data generate --workers n)

  - id: expert
    path: ../../nodes/metaworld-expert/metaworld_expert.py
    inputs:
      obs_full: sim/obs_full
    outputs: [action]
    output_types:
      action: std/core/v1/Float32

  - id: recorder
    path: ../../target/debug/dataset-recorder
    # The recorder must see every message: a deep queue instead of dora's default 10 (drop-oldest).
    inputs:
      image_main: {source: sim/image_corner4, queue_size: 1000, queue_policy: backpressure}
      image_wrist: {source: sim/image_gripper, queue_size: 1000, queue_policy: backpressure}
      state: {source: sim/state, queue_size: 1000, queue_policy: backpressure}
      environment_state: {source: sim/obs_full, queue_size: 1000, queue_policy: backpressure}
      action: {source: expert/action, queue_size: 1000, queue_policy: backpressure}
      instruction: {source: sim/instruction, queue_size: 100, queue_policy: backpressure}
      episode: {source: sim/episode, queue_size: 100, queue_policy: backpressure}
    env:
      OUT: data/demo
      IMAGE_SIZE: 128
      MAIN_VIEW: corner4
      WRIST_VIEW: gripper
      ENV_STATE_DIM: 39  # obs_full as observation.environment_state (object and goal positions: training time only)
