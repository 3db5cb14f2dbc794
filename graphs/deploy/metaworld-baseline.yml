# Closed loop in Meta-World with the pi0.5-style baseline (paper's "General" row):
#   sim -> vlm-prefix -> flow-denoiser -> chunk-broker -> sim
#   dora run graphs/deploy/metaworld-baseline.yml          (after `cargo build --workspace`)
#   unimpa eval --graph graphs/deploy/metaworld-baseline.yml --checkpoint checkpoints/small --episodes 10
# The prefix K/V is computed once per plan and read by all 10 Euler steps.
nodes:
  - id: sim
    path: ../../nodes/metaworld-sim/metaworld_sim.py
    inputs:
      action: safety/action
      tick: dora/timer/millis/500   # re-sends an observation left RESEND_MS without its action
    outputs: [image_corner4, image_gripper, state, obs_full, instruction, episode]
    env:
      TASKS: reach,push,pick-place,drawer-open,button-press-topdown
      EPISODES_PER_TASK: 10
      SEED: 1            # held-out initial conditions (the demonstrations use SEED 0)
      MAX_STEPS: 200
      IMAGE_SIZE: 128
      STOP_ON_SUCCESS: 1
      RESEND_MS: 5000     # a lost observation costs 5 s, not the run (0: off)
      RESULTS: ""
      TIMINGS: ""         # per-step latency file (unimpa bench step)
      PERTURB: ""         # camera,lighting,background,noise,robot,language (unimpa eval --perturb)
      PERTURB_STRENGTH: 1
      PERTURB_SEED: 0
      VIDEO_DIR: ""       # one GIF per episode (unimpa eval --video DIR)
      VIDEO_STRIDE: 1      # keep every k-th step in the video

  - id: vlm-prefix
    path: ../../target/debug/vlm-prefix
    # Every input on dora's daemon path (backpressure): with the camera frames on the
    # shared-memory path and the small messages on the daemon path, dora 1.1 was seen
    # holding back a `state` message for minutes (see docs/graphs.md, "Writing a graph").
    inputs:
      image_main: {source: sim/image_corner4, queue_size: 16, queue_policy: backpressure}
      image_wrist: {source: sim/image_gripper, queue_size: 16, queue_policy: backpressure}
      instruction: {source: sim/instruction, queue_size: 16, queue_policy: backpressure}
      state: {source: sim/state, queue_size: 16, queue_policy: backpressure}
      plan_request: {source: broker/plan_request, queue_size: 16, queue_policy: backpressure}
    outputs: [prefix]
    # Per-layer K/V of the paper preset is ~18 MB: keep it on the shared-memory path.
    shared_memory_pool_size: 128MB
    env:
      CHECKPOINT: ../../checkpoints/small
      IMAGE_SIZE: 128

  - id: flow-denoiser
    path: ../../target/debug/flow-denoiser
    inputs:
      prefix: vlm-prefix/prefix
    outputs: [action_chunk]
    env:
      CHECKPOINT: ../../checkpoints/small
      CHUNK: 10
      NOISE_SEED: 0
      NOISE_SCALE: 1       # sampling temperature of the flow source (0 = deterministic)

  - id: broker
    path: ../../target/debug/chunk-broker
    inputs:
      action_chunk: flow-denoiser/action_chunk
      state: sim/state
      episode: sim/episode
      tick: dora/timer/millis/500   # checks for a plan left open longer than REASK_MS
    outputs: [action, plan_request]
    env:
      CHUNK: 10
      REPLAN_STEPS: 5
      REASK_MS: 3000       # ask again for a chunk that has not come in 3 s (a lost message)
      ENSEMBLE: 0          # ACT temporal ensembling weight m (0 = off: execute the newest chunk)
      NORM: mean_std
      STATS: ../../checkpoints/small/stats.json

  # The last stage before the robot: limits, holds on non-finite input, clamp events
  # (operators/safety-envelope). The sim waits for every action, so no watchdog here;
  # on a robot set DEADLINE_MS to ~2 control periods and a tick timer.
  - id: safety
    path: ../../target/debug/safety-envelope
    inputs:
      action: broker/action
      state: sim/state
    outputs: [action, event]
    env:
      ACTION_DIM: 4
      STATE_DIM: 4
      ACTION_LOW: -1
      ACTION_HIGH: 1
      DEADLINE_MS: 0
