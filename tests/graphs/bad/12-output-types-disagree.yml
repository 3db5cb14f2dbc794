# expect: node 'sim': output_types.state is std/core/v1/UInt8, but metaworld-sim sends float32 (std/core/v1/Float32)
nodes:
  - id: sim
    path: ../../../nodes/metaworld-sim/metaworld_sim.py
    inputs:
      action: expert/action
    outputs: [image_corner4, image_gripper, state, obs_full, instruction, episode]
    output_types:
      state: std/core/v1/UInt8
    env:
      IMAGE_SIZE: 64
  - id: expert
    path: ../../../nodes/metaworld-expert/metaworld_expert.py
    inputs:
      obs_full: sim/obs_full
    outputs: [action]
  - id: recorder
    path: ../../../target/debug/dataset-recorder
    inputs:
      image_main: sim/image_corner4
      image_wrist: sim/image_gripper
      state: sim/state
      action: expert/action
      instruction: sim/instruction
      episode: sim/episode
    env:
      OUT: /tmp/never-written
      IMAGE_SIZE: 64
