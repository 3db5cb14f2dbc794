# Diagnostic, not a deployment: the baseline graph with the policy's state input wired to the
# sim's full 39-value observation (obs_full: hand, object and goal positions) instead of the
# 4-value proprio, for a run trained on the dataset's observation.environment_state:
#   unimpa train --config configs/train/small-recipe.yml --data data/mw100 --out runs/oracle \
#     --set data.augment.shift=0 --set data.state=observation.environment_state --set model.state_dim=39
#   unimpa eval --graph graphs/deploy/metaworld-oracle-state.yml --checkpoint runs/oracle --episodes 20 --seed 2
# It bounds what perfect localisation buys the same action expert (docs/policy-quality.md, "Reach").
# Differs from metaworld-baseline.yml only by the three `state` inputs and STATE_DIM.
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
      state: {source: sim/obs_full, queue_size: 16, queue_policy: backpressure}
      plan_request: {source: broker/plan_request, queue_size: 16, queue_policy: backpressure}
    outputs: [prefix]
    # Per-layer K/V of the paper preset is ~18 MB: keep it on the shared-memory path.
    shared_memory_pool_size: 128MB
    env:
      CHECKPOINT: ../../checkpoints/small
      IMAGE_SIZE: 128
      STATE_DIM: 39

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
      state: sim/obs_full
      episode: sim/episode
      tick: dora/timer/millis/500   # checks for a plan left open longer than REASK_MS
    outputs: [action, plan_request]
    env:
      CHUNK: 10
      REPLAN_STEPS: 5
      REASK_MS: 3000       # ask again for a chunk that has not come in 3 s (a lost message)
      ENSEMBLE: 0          # ACT temporal ensembling weight m (0 = off: execute the newest chunk)
      STATE_DIM: 39
      NORM: mean_std
      STATS: ../../checkpoints/small/stats.json

  # The last stage before the robot: limits, holds on non-finite input, clamp events
  # (operators/safety-envelope). The sim waits for every action, so no watchdog here;
  # on a robot set DEADLINE_MS to ~2 control periods and a tick timer.
  - id: safety
    path: ../../target/debug/safety-envelope
    inputs:
      action: broker/action
      state: sim/obs_full
    outputs: [action, event]
    env:
      ACTION_DIM: 4
      STATE_DIM: 39
      ACTION_LOW: -1
      ACTION_HIGH: 1
      DEADLINE_MS: 0
