# Smoke test of the built-in benchmark: Meta-World sim <-> scripted expert.
#
#   dora run graphs/data/expert-smoke.yml
#
# Relative `path:` values resolve against this file's directory, and nodes run
# with this directory as their working directory, so the relative RESULTS and
# SUMMARY paths below land in <repo>/out/expert-smoke/.
nodes:
  - id: sim
    path: ../../nodes/metaworld-sim/metaworld_sim.py
    inputs:
      action: expert/action
    outputs:
      - image_corner4
      - image_gripper
      - state
      - obs_full
      - instruction
      - episode
    env:
      TASKS: reach,push
      EPISODES_PER_TASK: "1"
      MAX_STEPS: "100"
      IMAGE_SIZE: "128"
      SEED: "0"
      RESULTS: ../../out/expert-smoke/results.jsonl

  - id: expert
    path: ../../nodes/metaworld-expert/metaworld_expert.py
    inputs:
      obs_full: sim/obs_full
    outputs:
      - action

  - id: sink
    path: ../../tests/nodes/episode_sink.py
    inputs:
      episode: sim/episode
      image_corner4: sim/image_corner4
    env:
      SUMMARY: ../../out/expert-smoke/summary.json
