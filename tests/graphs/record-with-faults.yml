# Integration test graph: the demonstration graph with a fault injector on the
# action path and a dump of everything the sim and expert sent.
nodes:
  - id: sim
    path: ../../nodes/metaworld-sim/metaworld_sim.py
    inputs:
      action: expert/action
    outputs: [image_corner4, image_gripper, state, obs_full, instruction, episode]
    env:
      TASKS: reach
      EPISODES_PER_TASK: 2
      SEED: 0
      MAX_STEPS: 100
      IMAGE_SIZE: 64
      RESULTS: ""

  - id: expert
    path: ../../nodes/metaworld-expert/metaworld_expert.py
    inputs:
      obs_full: sim/obs_full
    outputs: [action]

  - id: faults
    path: ../nodes/fault_injector.py
    inputs:
      # a Python node warming up must not lose actions to dora's default drop-oldest queue of 10
      action: {source: expert/action, queue_size: 1000, queue_policy: backpressure}
    outputs: [action]

  - id: dump
    path: ../nodes/frame_dump.py
    inputs:
      image_corner4: {source: sim/image_corner4, queue_size: 1000, queue_policy: backpressure}
      image_gripper: {source: sim/image_gripper, queue_size: 1000, queue_policy: backpressure}
      state: {source: sim/state, queue_size: 1000, queue_policy: backpressure}
      action: {source: expert/action, queue_size: 1000, queue_policy: backpressure}
    env:
      DUMP: frames.jsonl

  - id: recorder
    path: ../../target/debug/dataset-recorder
    inputs:
      image_main: {source: sim/image_corner4, queue_size: 1000, queue_policy: backpressure}
      image_wrist: {source: sim/image_gripper, queue_size: 1000, queue_policy: backpressure}
      state: {source: sim/state, queue_size: 1000, queue_policy: backpressure}
      action: {source: faults/action, queue_size: 1000, queue_policy: backpressure}
      instruction: {source: sim/instruction, queue_size: 100, queue_policy: backpressure}
      episode: {source: sim/episode, queue_size: 100, queue_policy: backpressure}
    env:
      OUT: dataset
      IMAGE_SIZE: 64
      UNIMPA_REJECT_LOG: rejects.jsonl
