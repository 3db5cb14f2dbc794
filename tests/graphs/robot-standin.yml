# A robot without the sim: two dora-hub style cameras (stand-ins sending exactly what
# opencv-video-capture sends: bgr8 and jpeg), a stand-in arm, observation-sync stamping
# control steps at 10 Hz, the shipped baseline policy, the broker, and the safety envelope
# with its watchdog (deadline 2 control periods) in front of the arm.
nodes:
  - id: camera_main
    path: ../nodes/fake_camera.py
    inputs:
      tick: dora/timer/millis/50
    outputs: [image]
    env: {ENCODING: bgr8}

  - id: camera_wrist
    path: ../nodes/fake_camera.py
    inputs:
      tick: dora/timer/millis/50
    outputs: [image]
    env: {ENCODING: jpeg}

  - id: arm
    path: ../nodes/fake_arm.py
    inputs:
      action: safety/action
      event: safety/event
      tick: dora/timer/millis/50
    outputs: [state]
    env: {SUMMARY: arm.json}

  - id: sync
    path: ../../target/debug/observation-sync
    inputs:
      camera_main: camera_main/image
      camera_wrist: camera_wrist/image
      state: arm/state
      tick: dora/timer/millis/100
    outputs: [image_main, image_wrist, state, instruction, episode]
    env:
      INSTRUCTION: press the button down from above
      MAX_AGE_MS: 500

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

  - id: broker
    path: ../../target/debug/chunk-broker
    inputs:
      action_chunk: flow-denoiser/action_chunk
      state: sync/state
      episode: sync/episode
      tick: dora/timer/millis/500   # checks for a plan left open longer than REASK_MS
    outputs: [action, plan_request, fault]
    env:
      CHUNK: 10
      REPLAN_STEPS: 5
      REASK_MS: 3000       # ask again for a chunk that has not come in 3 s (a lost message)
      NORM: mean_std
      STATS: ../../checkpoints/small/stats.json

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
      MAX_DELTA: 0.5
      WORKSPACE_LOW: -0.5,0.4,0.05
      WORKSPACE_HIGH: 0.5,0.9,0.3
      DELTA_SCALE: 0.01
      GRIPPER: 3
      DEADLINE_MS: 200
