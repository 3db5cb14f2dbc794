# The policy behind openpi's websocket protocol: any `openpi-client` (WebsocketClientPolicy)
# robot loop drives it without glue code (observation keys: LIBERO's by default).
#   robot: obs {observation/image, observation/wrist_image, observation/state, prompt}
#     -> server -> vlm-prefix -> flow-denoiser -> server -> {"actions": [K, D], "server_timing"}
#   dora run graphs/deploy/openpi-server.yml   then   WebsocketClientPolicy(host="localhost", port=8000)
# The baseline policy: UniMPA's action prior needs the executed actions, which the protocol does not report.
nodes:
  - id: server
    path: ../../nodes/openpi-server/openpi_server.py
    inputs:
      action_chunk: flow-denoiser/action_chunk
    outputs: [image_main, image_wrist, state, instruction, plan_request]
    env:
      HOST: 127.0.0.1
      PORT: 8000
      CHUNK: 10
      ACTION_DIM: 4
      STATE_DIM: 4
      STATS: ../../checkpoints/small/stats.json
      ACTION_LOW: -1
      ACTION_HIGH: 1
      EXIT_AFTER: 0          # stop after this many client connections (0 = serve forever)
      IMAGE_SIZE: 128        # views are resized to the policy's resolution
      MAX_FRAME_BYTES: 8388608  # a bigger frame closes its connection (1009)
      MAX_CLIENTS: 4         # open connections; one drives the robot at a time
      IDLE_TIMEOUT_S: 60     # a silent connection is closed (1008)
      # API_KEY: ...         # required by a non-loopback HOST (or ALLOW_UNAUTHENTICATED: 1)

  - id: vlm-prefix
    path: ../../target/debug/vlm-prefix
    inputs:
      image_main: {source: server/image_main, queue_size: 16, queue_policy: backpressure}
      image_wrist: {source: server/image_wrist, queue_size: 16, queue_policy: backpressure}
      instruction: {source: server/instruction, queue_size: 16, queue_policy: backpressure}
      state: {source: server/state, queue_size: 16, queue_policy: backpressure}
      plan_request: {source: server/plan_request, queue_size: 16, queue_policy: backpressure}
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
      NOISE_SEED: 0
      NOISE_SCALE: 1       # sampling temperature of the flow source (0 = deterministic)
