# head_node's parameters, each at its default (docs/topics.md has what they mean, docs/operating.md how
# params files are read). Copy this file, edit it, and start the node with it:
#   ros2 run vkd_policy head_node --ros-args --params-file head_node.yaml
# A name head_node does not have, or a value of the wrong type, stops the node with one line naming it.
head_node:
  ros__parameters:
    head: angle                # teacher | d512 | d16 | d8 | angle | amplitude (changeable at runtime)
    env: cartpole              # cartpole | acrobot
    teacher_checkpoint: ""     # empty: the shipped models/teachers/<env>_seed0.pt
    head_checkpoint: ""        # one file, used whatever `head` is; empty: the one for `head` in heads_dir
    heads_dir: ""              # <heads_dir>/<env>_seed0_<head>.pt or <heads_dir>/<head>/best.pt; empty: models/heads
    backend: fused             # fused | default.qubit | lightning.qubit
    device: cpu                # cpu | cuda
    shots: 0                   # VQC heads: <Z> from this many joint samples per frame; 0: exact (changeable)
    noise: ""                  # VQC heads: e.g. "depol=1e-3,depol2=1e-2,readout=0.02"; empty: none (changeable)
    device_model: ""           # VQC heads: an IBM fake backend, e.g. FakeTorino; empty: none (changeable)
    readout_seed: 0            # seed of the shot sampler and the device model's transpilation
    threads: 1                 # torch CPU threads (read-only)
    input: stacked             # stacked | frames (read-only)
    image_topic: vkd/image     # frames input: the camera topic (read-only)
    image_transport: any       # frames input: any | raw | compressed (read-only)
    stack_timeout_s: 1.0       # frames input: a bigger gap between stamps restarts the stack
    autostart: true            # configure -> activate at start; false: wait for change_state (read-only)
