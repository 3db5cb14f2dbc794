# expect: node 'recorder': input 'state': source 'sim' is not of the form 'node/output'
nodes:
  - id: sim
    path: ../../../nodes/metaworld-sim/metaworld_sim.py
    inputs:
      action: expert/action
    outputs: [image_corner4, image_gripper, state, obs_full, instruction, episode]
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
      state: sim
      action: expert/action
      instruction: sim/instruction
      episode: sim/episode
    env:
      OUT: /tmp/never-written
      IMAGE_SIZE: 64
