# The player's parameters (all read-only; docs/topics.md has what they mean, docs/operating.md how
# params files are read). `bag` is required: set it here, or after the file (a later -p wins):
#   ros2 run vkd_train player --ros-args --params-file player.yaml -p bag:=bags/cp0
player:
  ros__parameters:
    bag: ""                    # KD bag directory to replay (required)
    mode: lockstep             # lockstep | rate
    rate_hz: 50.0              # rate mode: observations per second
    answer_wait_s: 1.0         # rate mode: after the last observation, wait this long for late answers (s)
    patience_s: 5.0            # lockstep: warn when an observation has waited this long (s)
    wait_for_head_s: 10.0      # rate mode: wait up to this long for a head before the first observation (s)
