# Closed loop in Meta-World with UniMPA (World Expert + prototype-biased flow), latent/pixel heads and
# visual retrieval off as in the paper:
#   sim -> vlm-prefix -> world-expert (once per plan: Z_tr + world K/V)
#       -> flow-denoiser (10 Euler steps reading prefix + world K/V, from eps + lambda_p * P_a)
#          <- action-prior (action history -> Action-Visual bank -> P_a)
#       -> chunk-broker -> sim
#   memory-writer: online memory growth, off unless GROW=1 (`--set GROW=1`): each successful
#   rollout is appended to BANK, which must then be a full bank (visual side included: `unimpa memory
#   bank ...`, docs/memory-bank.md): --set GROW=1 --set BANK=<a copy of it>. The default BANK is the
#   shipped deployment bank (`unimpa memory deploy-bank`: the same entries without the visual side).
#   unimpa eval --graph graphs/deploy/metaworld.yml --checkpoint runs/unimpa-small --episodes 10
# The default CHECKPOINT is checkpoints/unimpa-mw-reach300-dart (UniMPA's model trained with the action loss and
# the privileged head on data/mw-reach300-dart, 91.2% on seed 1; trained without a prior, so the denoiser keeps
# the plain source and ignores PRIOR: bias); the full stage-2 run (L_lat, L_pix, prior) is
# checkpoints/unimpa-small-pix.
# Differs from metaworld-baseline.yml only by the world-expert, action-prior and memory-writer
# nodes, the denoiser's WORLD/PRIOR/LAMBDA_P and the sim's memory input (video panel).
nodes:
  - id: sim
    path: ../../nodes/metaworld-sim/metaworld_sim.py
    inputs:
      action: safety/action
      tick: dora/timer/millis/500   # re-sends an observation left RESEND_MS without its action
      memory: action-prior/prior   # the best match's episode/frame, for the video's memory panel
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
      CHECKPOINT: ../../checkpoints/unimpa-mw-reach300-dart
      IMAGE_SIZE: 128

  - id: world-expert
    path: ../../target/debug/world-expert
    inputs:
      prefix: vlm-prefix/prefix
    outputs: [world]
    shared_memory_pool_size: 32MB
    env:
      CHECKPOINT: ../../checkpoints/unimpa-mw-reach300-dart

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
      CHECKPOINT: ../../checkpoints/unimpa-mw-reach300-dart
      CHUNK: 10
      NOISE_SEED: 0
      NOISE_SCALE: 1       # sampling temperature of the flow source (0 = deterministic)
      WORLD: input
      PRIOR: bias
      LAMBDA_P: 1.0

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
      STATS: ../../checkpoints/unimpa-mw-reach300-dart/stats.json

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
