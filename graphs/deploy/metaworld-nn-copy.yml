# Closed loop with the "NN action copy" row of Tab. ablation_action_prior: no policy at all —
# the action history queries the Action-Visual bank and the nearest entry's stored chunk is executed:
#   sim -> broker -(plan_request, executed actions)-> action-prior (VARIANT nn-copy) -> broker -> sim
#   unimpa memory bank --run checkpoints/memory-small --data data/demo --out checkpoints/memory-small/bank.umb
#   unimpa eval --graph graphs/deploy/metaworld-nn-copy.yml --episodes 10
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

  - id: action-prior
    path: ../../target/debug/action-prior
    inputs:
      action: {source: safety/action, queue_size: 64, queue_policy: backpressure}
      plan_request: {source: broker/plan_request, queue_size: 16, queue_policy: backpressure}
    outputs: [prior, action_chunk]
    env:
      MEMORY: ../../checkpoints/memory-small
      BANK: ../../checkpoints/memory-small/deploy-bank.umb
      VARIANT: nn-copy
      RETRIEVAL: coarse-to-fine
      CHUNK: 10
      ACTION_DIM: 4

  - id: broker
    path: ../../target/debug/chunk-broker
    inputs:
      action_chunk: action-prior/action_chunk
      state: sim/state
      episode: sim/episode
      tick: dora/timer/millis/500   # checks for a plan left open longer than REASK_MS
    outputs: [action, plan_request]
    env:
      CHUNK: 10
      REPLAN_STEPS: 5
      REASK_MS: 3000       # ask again for a chunk that has not come in 3 s (a lost message)
      NORM: mean_std
      STATS: ../../data/demo/meta/stats.json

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
