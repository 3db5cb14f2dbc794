node: metaworld-expert
description: Meta-World v3 scripted expert (metaworld.policies), one action per full observation
params: {}
inputs:
  obs_full: {dtype: float32, shape: [39], required: true}
outputs:
  action: {dtype: float32, shape: [4]}
