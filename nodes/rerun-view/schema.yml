node: rerun-view
description: shows the graph in the Rerun viewer (or writes a .rrd recording); image_*, text_* and series_* inputs
params:
  S: {}                      # free: unified with whatever the peer says
  K: {}
  D: {}
inputs:
  image_corner4: {dtype: uint8, shape: [S, S, 3], encoding: rgb8, required: false}
  image_gripper: {dtype: uint8, shape: [S, S, 3], encoding: rgb8, required: false}
  text_instruction: {dtype: utf8, shape: [1], required: false}
  text_plan: {dtype: utf8, shape: [1], required: false}
  series_action: {dtype: float32, shape: [D], required: false}
  series_chunk: {dtype: float32, shape: [K, D], required: false}
outputs: {}
