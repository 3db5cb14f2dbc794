# graphs/deploy/metaworld.yml plus the pixel head's predicted future in the rollout video (paper
# Fig. pixel_future_vis): the `pixel-future` node (operators/pixel-future) takes each plan's Z_tr
# (world-expert), the planned chunk (flow-denoiser), the step's camera views and the executed
# actions, runs the run's trigger gate on r_lat(h_lat(Z_tr), V-JEPA(view)) and the chunk's motion,
# and when it opens retrieves the visual memory with the predicted features and decodes h_pix's frame
# t + Delta, which the sim's video shows next to the frame that came (FUTURE_PANEL). Nothing it
# computes reaches the actions. It needs a stage-2 run with a pixel head (the default,
# checkpoints/unimpa-small-pix) and a full bank of MEMORY, visual side included (a deployment bank
# has none): `bash scripts/unimpa_data.sh data/demo` makes one.
#   unimpa eval --graph graphs/deploy/metaworld-future.yml --checkpoint checkpoints/unimpa-small-pix \
#     --episodes 1 --video DIR --set VISUAL_BANK=$PWD/data/demo/features/bank-memory-small.umb
# Each episode's results row counts the plans, the gate's openings and the mean r_lat (sim input
# `gate`), with or without --video. Differs from metaworld.yml only by that node, the sim's future
# and gate inputs and FUTURE_PANEL, and the default checkpoint.
nodes:
  - id: sim
    path: ../../nodes/metaworld-sim/metaworld_sim.py
    inputs:
      action: safety/action
      tick: dora/timer/millis/500   # re-sends an observation left RESEND_MS without its action
      memory: action-prior/prior   # the best match's episode/frame, for the video's memory panel
      future: pixel-future/future  # h_pix's predicted frames, for the video's future panel
      gate: pixel-future/gate      # m_t and r_lat of every plan: gate_plans/gate_open/r_lat_mean per episode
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
      MEMORY_FRAMES: ""   # the dataset the BANK was built from: the video shows each retrieved frame
      FUTURE_PANEL: 1     # the video shows the pixel-future node's predictions

  - id: vlm-prefix
    path: ../../target/debug/vlm-prefix
    inputs:
      image_main: {source: sim/image_corner4, queue_size: 16, queue_policy: backpressure}
      image_wrist: {source: sim/image_gripper, queue_size: 16, queue_policy: backpressure}
      instruction: {source: sim/instruction, queue_size: 16, queue_policy: backpressure}
      state: {source: sim/state, queue_size: 16, queue_policy: backpressure}
      plan_request: {source: broker/plan_request, queue_size: 16, queue_policy: backpressure}
    outputs: [prefix]
    shared_memory_pool_size: 128MB
    env:
      CHECKPOINT: ../../checkpoints/unimpa-small-pix
      IMAGE_SIZE: 128

  - id: world-expert
    path: ../../target/debug/world-expert
    inputs:
      prefix: vlm-prefix/prefix
    outputs: [world]
    shared_memory_pool_size: 32MB
    env:
      CHECKPOINT: ../../checkpoints/unimpa-small-pix

  - id: action-prior
    path: ../../target/debug/action-prior
    inputs:
      action: {source: safety/action, queue_size: 64, queue_policy: backpressure}
      plan_request: {source: broker/plan_request, queue_size: 16, queue_policy: backpressure}
    outputs: [prior, action_chunk]
    env:
      MEMORY: ../../checkpoints/memory-small
      BANK: ../../checkpoints/memory-small/deploy-bank.umb
      VARIANT: biased-flow
      RETRIEVAL: coarse-to-fine
      CHUNK: 10
      ACTION_DIM: 4

  - id: memory-writer
    path: ../../target/debug/memory-writer
    inputs:
      image_main: {source: sim/image_corner4, queue_size: 16, queue_policy: backpressure}
      image_wrist: {source: sim/image_gripper, queue_size: 16, queue_policy: backpressure}
      action: {source: safety/action, queue_size: 64, queue_policy: backpressure}
      episode: {source: sim/episode, queue_size: 16, queue_policy: backpressure}
    env:
      GROW: 0
      MEMORY: ../../checkpoints/memory-small
      BANK: ../../checkpoints/memory-small/deploy-bank.umb
      VJEPA: ../../checkpoints/vjepa-small/model
      IMAGE_SIZE: 128
      ACTION_DIM: 4

  - id: flow-denoiser
    path: ../../target/debug/flow-denoiser
    inputs:
      prefix: vlm-prefix/prefix
      world: world-expert/world
      prior: {source: action-prior/prior, queue_size: 16, queue_policy: backpressure}
    outputs: [action_chunk]
    env:
      CHECKPOINT: ../../checkpoints/unimpa-small-pix
      CHUNK: 10
      NOISE_SEED: 0
      NOISE_SCALE: 1       # sampling temperature of the flow source (0 = deterministic)
      WORLD: input
      PRIOR: bias
      LAMBDA_P: 1.0


  # The trigger gate and h_pix at the plan steps, for the video (display only).
  - id: pixel-future
    path: ../../target/debug/pixel-future
    inputs:
      world: world-expert/world
      action_chunk: {source: flow-denoiser/action_chunk, queue_size: 16, queue_policy: backpressure}
      image_main: {source: sim/image_corner4, queue_size: 16, queue_policy: backpressure}
      image_wrist: {source: sim/image_gripper, queue_size: 16, queue_policy: backpressure}
      action: {source: safety/action, queue_size: 64, queue_policy: backpressure}
    outputs: [gate, future]
    env:
      CHECKPOINT: ../../checkpoints/unimpa-small-pix
      MEMORY: ../../checkpoints/memory-small
      VISUAL_BANK: ""     # required: a full bank of MEMORY (see above)
      VJEPA: ../../checkpoints/vjepa-small/model
      IMAGE_SIZE: 128
      CHUNK: 10
      ACTION_DIM: 4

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
      STATS: ../../checkpoints/unimpa-small-pix/stats.json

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
