# UniMPA for a robot process that does not run dora: the sim's place is taken by
# operators/iceoryx2-bridge, which serves two iceoryx2 publish/subscribe services
#   {SERVICE}/observation  robot -> policy  unimpa::Observation  (views rgb8 <= 256x256, state, instruction)
#   {SERVICE}/action       policy -> robot  unimpa::ActionCommand (the envelope's command, per step)
# Payload layouts: `target/debug/iceoryx2-bridge --layout`; a Python client that writes
# frames into the shared-memory sample: operators/iceoryx2-bridge/python/unimpa_iceoryx2.py.
#   dora run graphs/deploy/iceoryx2.yml   then   python tests/robot/iceoryx2_episode.py
# Differs from metaworld.yml by the robot node (bridge instead of sim) and no memory-writer.
nodes:
  - id: robot
    path: ../../target/debug/iceoryx2-bridge
    inputs:
      tick: dora/timer/millis/1          # how often the observation service is polled
      action: safety/action
    outputs: [image_main, image_wrist, state, instruction, episode]
    env:
      SERVICE: unimpa
      STATE_DIM: 4
      ACTION_DIM: 4

  - id: vlm-prefix
    path: ../../target/debug/vlm-prefix
    inputs:
      image_main: {source: robot/image_main, queue_size: 16, queue_policy: backpressure}
      image_wrist: {source: robot/image_wrist, queue_size: 16, queue_policy: backpressure}
      instruction: {source: robot/instruction, queue_size: 16, queue_policy: backpressure}
      state: {source: robot/state, queue_size: 16, queue_policy: backpressure}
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

  - id: broker
    path: ../../target/debug/chunk-broker
    inputs:
      action_chunk: flow-denoiser/action_chunk
      state: robot/state
      episode: robot/episode
      tick: dora/timer/millis/500   # checks for a plan left open longer than REASK_MS
    outputs: [action, plan_request]
    env:
      CHUNK: 10
      REPLAN_STEPS: 5
      REASK_MS: 3000       # ask again for a chunk that has not come in 3 s (a lost message)
      NORM: mean_std
      STATS: ../../checkpoints/unimpa-small-pix/stats.json

  # The robot waits for each step's command (lock-step), so no watchdog here; a robot that
  # runs on its own clock sets DEADLINE_MS to ~2 control periods and adds a tick timer.
  - id: safety
    path: ../../target/debug/safety-envelope
    inputs:
      action: broker/action
      state: robot/state
    outputs: [action, event]
    env:
      ACTION_DIM: 4
      STATE_DIM: 4
      ACTION_LOW: -1
      ACTION_HIGH: 1
      DEADLINE_MS: 0
