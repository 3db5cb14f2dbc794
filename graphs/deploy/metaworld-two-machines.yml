# graphs/deploy/metaworld.yml split over two machines: the robot side (sim, chunk broker, safety
# envelope, memory writer) on daemon `robot`, the policy operators (vlm-prefix, world-expert,
# action-prior, flow-denoiser) on daemon `policy` — differs from metaworld.yml only by the deploy keys
# and by dropping `queue_policy: backpressure` from the inputs fed by the robot side: dora 1.1 pins an
# output with a backpressure consumer to its daemon path (dora-node-api node/mod.rs,
# `declare_output_publishers`), and the sim's image sends to a consumer under the other daemon then
# hung in `control_channel.send_message` (2 runs in 10 here; 10 of 10 pass without). The loop is in
# lockstep (one observation in flight), so the queues never fill.
#   policy host:  dora coordinator   and   dora daemon --machine-id policy
#   robot host:   dora daemon --machine-id robot --coordinator-addr <policy host IP>
#   (without multicast between the hosts, give each daemon --zenoh-listen <own IP>:<port>
#    --zenoh-connect tcp/<other IP>:<port> --zenoh-no-multicast, as tests/dora_graphs.rs does)
#   either host:  dora start graphs/deploy/metaworld-two-machines.yml --attach
# Paths must exist on the machine that runs the node (build the workspace on both, or set
# `deploy: {working_dir: ...}`); a test runs both daemons on this machine over loopback.
nodes:
  - id: sim
    deploy: {machine: robot}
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
    deploy: {machine: policy}
    path: ../../target/debug/vlm-prefix
    inputs:
      image_main: {source: sim/image_corner4, queue_size: 16}
      image_wrist: {source: sim/image_gripper, queue_size: 16}
      instruction: {source: sim/instruction, queue_size: 16}
      state: {source: sim/state, queue_size: 16}
      plan_request: {source: broker/plan_request, queue_size: 16}
    outputs: [prefix]
    shared_memory_pool_size: 128MB
    env:
      CHECKPOINT: ../../checkpoints/unimpa-mw-reach300-dart
      IMAGE_SIZE: 128

  - id: world-expert
    deploy: {machine: policy}
    path: ../../target/debug/world-expert
    inputs:
      prefix: vlm-prefix/prefix
    outputs: [world]
    shared_memory_pool_size: 32MB
    env:
      CHECKPOINT: ../../checkpoints/unimpa-mw-reach300-dart

  - id: action-prior
    deploy: {machine: policy}
    path: ../../target/debug/action-prior
    inputs:
      action: {source: safety/action, queue_size: 64}
      plan_request: {source: broker/plan_request, queue_size: 16}
    outputs: [prior, action_chunk]
    env:
      MEMORY: ../../checkpoints/memory-small
      BANK: ../../checkpoints/memory-small/deploy-bank.umb
      VARIANT: biased-flow
      RETRIEVAL: coarse-to-fine
      CHUNK: 10
      ACTION_DIM: 4

  - id: memory-writer
    deploy: {machine: robot}
    path: ../../target/debug/memory-writer
    inputs:
      image_main: {source: sim/image_corner4, queue_size: 16}
      image_wrist: {source: sim/image_gripper, queue_size: 16}
      action: {source: safety/action, queue_size: 64}
      episode: {source: sim/episode, queue_size: 16}
    env:
      GROW: 0
      MEMORY: ../../checkpoints/memory-small
      BANK: ../../checkpoints/memory-small/deploy-bank.umb
      VJEPA: ../../checkpoints/vjepa-small/model
      IMAGE_SIZE: 128
      ACTION_DIM: 4

  - id: flow-denoiser
    deploy: {machine: policy}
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
    deploy: {machine: robot}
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
      NORM: mean_std
      STATS: ../../checkpoints/unimpa-mw-reach300-dart/stats.json

  # The last stage before the robot: limits, holds on non-finite input, clamp events
  # (operators/safety-envelope). The sim waits for every action, so no watchdog here;
  # on a robot set DEADLINE_MS to ~2 control periods and a tick timer.
  - id: safety
    deploy: {machine: robot}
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
