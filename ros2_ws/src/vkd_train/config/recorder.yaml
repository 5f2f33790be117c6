# The recorder's parameters (all read-only; docs/topics.md and docs/bags.md have what they mean,
# docs/operating.md how params files are read). `teacher` and `out` are required: set them here, or
# after the file (a later -p wins):
#   ros2 run vkd_train recorder --ros-args --params-file recorder.yaml -p teacher:=models/teachers/cartpole_seed0.pt -p out:=bags/cp1
recorder:
  ros__parameters:
    teacher: ""                # teacher checkpoint that acts and labels every step (required)
    out: ""                    # bag directory to create, never overwritten (required)
    episodes: 0                # episode results to record, then stop (0: see min_steps, or until stopped)
    min_steps: 0               # stop at the first episode end once this many steps are recorded (0: off)
    block_steps: 64            # steps per written block
    max_pending: 1000          # answered observations kept while they wait for their transition
    provenance_b64: ""         # the bag's provenance, base64 JSON (vkd record passes it)
