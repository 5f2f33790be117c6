# camera_node's parameters (all read-only; docs/cameras.md has what they mean, docs/operating.md how
# params files are read). `source` is required: set it here, or give it after the file,
#   ros2 run vkd_env camera_node --ros-args --params-file camera_node.yaml -p source:=/dev/video0
# (a later -p wins over the file).
camera_node:
  ros__parameters:
    source: ""                 # video file, image folder, /dev/videoN or camera index N (required)
    image_topic: vkd/image     # the frames' topic; compressed ones on <image_topic>/compressed
    encoding: bgr8             # bgr8 | rgb8 | mono8
    compressed: false          # also publish each frame compressed
    compression: png           # png | jpeg (compressed: true only)
    rate_hz: 30.0              # frames per second (0: as fast as the source is read)
    loop: false                # start the source again at its end
    wait_for_subscriber_s: 5.0 # before the first frame, wait this long for `subscribers` subscribers
    subscribers: 1
