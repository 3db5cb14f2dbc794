# graphs/deploy/metaworld.yml plus a live view in the Rerun viewer (dora-hub's viewer): the
# `rerun` node (nodes/rerun-view, the rerun-sdk Python package) shows both camera views, the
# instruction, every executed action (series_action/0..3), every action chunk the flow denoiser
# plans (series_chunk/0..39: K=10 steps x 4) and each plan request (text_plan: when the broker
# re-plans), on the timelines `step` and `episode`. Differs from metaworld.yml only by that node.
#   unimpa eval --graph graphs/deploy/metaworld-rerun.yml --checkpoint checkpoints/unimpa-mw-reach300-dart --episodes 1
# RRD empty opens the viewer (needs a display); RRD=FILE writes a recording that `rerun FILE`
# opens later (what CI does: tests/python/test_rerun_view.py reads it back with the rerun SDK).
# Not dora-hub's `dora-rerun` node: its newest PyPI release (0.5.0) speaks dora-node-api 0.5 and
# cannot register with the dora 1.1 daemon (nodes/rerun-view/rerun_view.py says more).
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

  - id: rerun
    path: ../../nodes/rerun-view/rerun_view.py
    inputs:
      # backpressure: a viewer that stalls (a slow first frame, a busy machine) catches up
      # instead of losing the oldest frames; the sim does not wait for it.
      image_corner4: {source: sim/image_corner4, queue_size: 64, queue_policy: backpressure}
      image_gripper: {source: sim/image_gripper, queue_size: 64, queue_policy: backpressure}
      text_instruction: {source: sim/instruction, queue_size: 64, queue_policy: backpressure}
      text_plan: {source: broker/plan_request, queue_size: 64, queue_policy: backpressure}
      series_action: {source: safety/action, queue_size: 64, queue_policy: backpressure}
      series_chunk: {source: flow-denoiser/action_chunk, queue_size: 64, queue_policy: backpressure}
    env:
      RRD: ""             # a .rrd file to write instead of opening the viewer
