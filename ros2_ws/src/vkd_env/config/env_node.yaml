# env_node's parameters, each at its default (all read-only; docs/topics.md has what they mean,
# docs/operating.md how params files are read). Start the node with a copy:
#   ros2 run vkd_env env_node --ros-args --params-file env_node.yaml
env_node:
  ros__parameters:
    env: cartpole              # cartpole | acrobot
    seed: 0                    # seed of episode 0; episode k resets with seed + k
    episodes: 0                # episodes to run, then exit (0 = forever)
    mode: lockstep             # lockstep | realtime
    rate_hz: 50.0              # realtime mode: steps per second
    renderer: fast             # fast | gymnasium
    resend_s: 1.0              # lockstep: re-send an unanswered observation after this long (s)
    publish: stacked           # stacked | frames | both
    frame_format: mono8        # frames: mono8 | rgb8 (publish: frames or both only)
    compressed: false          # frames: also compressed on vkd/image/compressed (publish: frames or both only)
    compression: png           # compressed: png (lossless) | jpeg (lossy)
    autostart: true            # configure -> activate at start; false: wait for change_state
