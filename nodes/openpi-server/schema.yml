node: openpi-server
description: openpi websocket policy server (msgpack-numpy) in front of a policy graph; each request becomes one observation + plan request
params:
  K: {env: CHUNK, default: 10}
  D: {env: ACTION_DIM, default: 4}
  SD: {env: STATE_DIM, default: 4}
  H: {}
  W: {}
inputs:
  action_chunk: {dtype: float32, shape: [K, D]}
outputs:
  image_main: {dtype: uint8, shape: [H, W, 3], encoding: rgb8}
  image_wrist: {dtype: uint8, shape: [H, W, 3], encoding: rgb8}
  state: {dtype: float32, shape: [SD]}
  instruction: {dtype: utf8, shape: [1]}
  plan_request: {dtype: utf8, shape: [1]}
