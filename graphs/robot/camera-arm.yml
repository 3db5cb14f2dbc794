# A real robot: two USB cameras through dora-hub's opencv-video-capture, your arm's dora node,
# and the UniMPA policy with the safety envelope in front of the arm. Not run in CI (no hardware);
# tests/graphs/robot-standin.yml is the same wiring with stand-in camera and arm nodes, and runs.
#   pip install opencv-video-capture   (dora-hub)   then   dora run graphs/robot/camera-arm.yml
# Replace `arm` with your arm's node: it must take `action` ([dx, dy, dz, gripper], raw units)
# and send `state` (float32 [4]: end-effector xyz + gripper) at the control rate.
nodes:
  - id: camera_main
    build: pip install opencv-video-capture
    path: opencv-video-capture
    inputs:
      tick: dora/timer/millis/33
    outputs: [image]
    env: {CAPTURE_PATH: 0, IMAGE_WIDTH: 640, IMAGE_HEIGHT: 480}

  - id: camera_wrist
    build: pip install opencv-video-capture
    path: opencv-video-capture
    inputs:
      tick: dora/timer/millis/33
    outputs: [image]
    env: {CAPTURE_PATH: 2, IMAGE_WIDTH: 640, IMAGE_HEIGHT: 480, ENCODING: jpeg}

  - id: arm
    path: ../../tests/nodes/fake_arm.py     # <- your arm node here
    inputs:
      action: safety/action
      event: safety/event
      tick: dora/timer/millis/50
    outputs: [state]

  - id: sync
    path: ../../target/debug/observation-sync
    inputs:
      camera_main: camera_main/image
      camera_wrist: camera_wrist/image
      state: arm/state
      tick: dora/timer/millis/100          # the control rate (10 Hz)
    outputs: [image_main, image_wrist, state, instruction, episode]
    env:
      INSTRUCTION: press the button down from above
      MAX_AGE_MS: 200

  - id: vlm-prefix
    path: ../../target/debug/vlm-prefix
    inputs:
      image_main: {source: sync/image_main, queue_size: 16, queue_policy: backpressure}
      image_wrist: {source: sync/image_wrist, queue_size: 16, queue_policy: backpressure}
      instruction: {source: sync/instruction, queue_size: 16, queue_policy: backpressure}
      state: {source: sync/state, queue_size: 16, queue_policy: backpressure}
      plan_request: {source: broker/plan_request, queue_size: 16, queue_policy: backpressure}
    outputs: [prefix]
    shared_memory_pool_size: 128MB
    env: {CHECKPOINT: ../../checkpoints/unimpa-small-pix}

  - id: world-expert
    path: ../../target/debug/world-expert
    inputs: {prefix: vlm-prefix/prefix}
    outputs: [world]
    env: {CHECKPOINT: ../../checkpoints/unimpa-small-pix}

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
      CHUNK: 10
      ACTION_DIM: 4

  - id: flow-denoiser
    path: ../../target/debug/flow-denoiser
    inputs:
      prefix: vlm-prefix/prefix
      world: world-expert/world
      prior: {source: action-prior/prior, queue_size: 16, queue_policy: backpressure}
    outputs: [action_chunk]
    restart_policy: on-failure               # a crashed denoiser comes back; the arm holds meanwhile
    env: {CHECKPOINT: ../../checkpoints/unimpa-small-pix, CHUNK: 10, WORLD: input, PRIOR: bias, LAMBDA_P: 1.0}

  - id: broker
    path: ../../target/debug/chunk-broker
    inputs:
      action_chunk: flow-denoiser/action_chunk
      state: sync/state
      episode: sync/episode
      tick: dora/timer/millis/500   # checks for a plan left open longer than REASK_MS
    outputs: [action, plan_request, fault]
    env: {CHUNK: 10, REASK_MS: 3000, REPLAN_STEPS: 5, NORM: mean_std, STATS: ../../checkpoints/unimpa-small-pix/stats.json}

  - id: safety
    path: ../../target/debug/safety-envelope
    inputs:
      action: broker/action
      fault: broker/fault
      state: arm/state
      tick: dora/timer/millis/10
    outputs: [action, event]
    env:
      ACTION_DIM: 4
      STATE_DIM: 4
      MAX_STEP: 1.0
      MAX_DELTA: 0.5
      WORKSPACE_LOW: -0.5,0.4,0.05           # your robot's reachable box, metres
      WORKSPACE_HIGH: 0.5,0.9,0.3
      DELTA_SCALE: 0.01
      GRIPPER: 3
      GRIPPER_HYSTERESIS: 0.2
      DEADLINE_MS: 200                       # 2 control periods
