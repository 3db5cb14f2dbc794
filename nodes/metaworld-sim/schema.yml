node: metaworld-sim
description: Meta-World v3 closed-loop simulator (seeded episodes, two RGB cameras, proprio and full observation)
params:                      # symbolic dimensions bound from the node's env in the graph
  S: {env: IMAGE_SIZE, default: 128}
  K: {}                      # free: unified with whatever the peer says
  P: {}
inputs:
  action: {dtype: float32, shape: [4], required: false}
  action_chunk: {dtype: float32, shape: [K, 4], required: false}
  # the action prior's answers: only their match_episode/match_t metadata is read, for the
  # video's memory panel (VIDEO_DIR + MEMORY_FRAMES)
  memory: {dtype: float32, shape: [K, 4], required: false}
  # the pixel-future node's predicted frames, for the video's future panel (VIDEO_DIR +
  # FUTURE_PANEL=1)
  future: {dtype: uint8, shape: [P, P, 3], encoding: rgb8, required: false}
  # the pixel-future node's m_t per plan (metadata r_lat): counted in the results row
  gate: {dtype: float32, shape: [1], required: false}
  # dora/timer/millis/N: an observation left RESEND_MS without its action is sent again
  tick: {dtype: utf8, shape: [], required: false, timer: true}
required_one_of: [[action, action_chunk]]
outputs:
  image_corner4: {dtype: uint8, shape: [S, S, 3], encoding: rgb8}
  image_gripper: {dtype: uint8, shape: [S, S, 3], encoding: rgb8}
  state: {dtype: float32, shape: [4]}
  obs_full: {dtype: float32, shape: [39]}
  instruction: {dtype: utf8, shape: [1]}
  episode: {dtype: utf8, shape: [1]}
