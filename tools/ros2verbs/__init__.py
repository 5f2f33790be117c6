"""The verbs of vkd's ``ros2`` stand-in (``tools/ros2``), one module per verb.

``cli`` builds the command line and runs a verb; ``graph`` holds what the verbs share (one hidden
rclpy node per call, discovery waits, name resolution, QoS matching, Ctrl-C handling); ``yamlmsg``
prints messages the way ``ros2 topic echo`` does. ``docs/ros2_cli.md`` shows each verb's output.
"""
