"""``player``: replays a bag's recorded observations onto ``/vkd/observation``.

``ros2 run vkd_train player --ros-args -p bag:=PATH [-p mode:=lockstep|rate] [-p rate_hz:=50.0]``

Each observation keeps its recorded stamp, so a policy's answer joins the recorded step by stamp.
``rate`` publishes at ``rate_hz``; ``lockstep`` (default) publishes the next observation only when
the answer (``/vkd/action``, same stamp) to the previous one has arrived, so a student runs on the
teacher's data at its own speed. At the end it prints how often the answers agreed with the
recorded teacher actions.
"""
from __future__ import annotations

import sys
import time

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from sensor_msgs.msg import Joy

from vkd_env.topics import ACTION_QOS, ACTION_TOPIC, OBS_QOS, OBS_TOPIC, observation_to_image, stamp_to_ns
from vkd_env.spin import spin_until


class PlayerNode(Node):
    def __init__(self) -> None:
        super().__init__("player")
        ro = ParameterDescriptor(read_only=True)
        self.declare_parameter("bag", "", ro)
        self.declare_parameter("mode", "lockstep", ro)
        self.declare_parameter("rate_hz", 50.0, ro)
        from vkd_train.bags.dataset import read_bag, read_observations

        path = self.get_parameter("bag").value
        self.stamps, self.frames = read_observations(path)
        arrays = read_bag(path)
        self.teacher_actions = dict(zip(arrays.stamps.tolist(), arrays.actions.tolist()))
        self.mode = self.get_parameter("mode").value
        self.pub = self.create_publisher(type(observation_to_image(self.frames[0], 0, "")), OBS_TOPIC, OBS_QOS)
        self.create_subscription(Joy, ACTION_TOPIC, self._on_action, ACTION_QOS)
        self.answers: dict[int, int] = {}
        self.next = 0
        self.done = False
        if self.mode == "rate":
            self.create_timer(1.0 / float(self.get_parameter("rate_hz").value), self._publish_next)
        else:
            self._publish_next()
        self.get_logger().info(f"playing {len(self.stamps)} observations from {path} ({self.mode})")

    def _publish_next(self) -> None:
        if self.next >= len(self.stamps):
            if self.mode == "rate":
                self.done_at = getattr(self, "done_at", time.monotonic() + 1.0)
                self.done = time.monotonic() > self.done_at
            return
        k = self.next
        self.pub.publish(observation_to_image(self.frames[k], int(self.stamps[k]), f"bag/{k}"))
        self.next += 1

    def _on_action(self, msg: Joy) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        if stamp in self.teacher_actions and len(msg.buttons) == 1:
            self.answers[stamp] = int(msg.buttons[0])
        if self.mode == "lockstep" and stamp == int(self.stamps[self.next - 1]):
            if self.next >= len(self.stamps):
                self.done = True
            else:
                self._publish_next()

    def summary(self) -> str:
        agree = [self.answers[s] == self.teacher_actions[s] for s in self.answers]
        rate = float(np.mean(agree)) if agree else float("nan")
        return f"answered {len(self.answers)}/{len(self.stamps)} observations; action agreement with the teacher {rate:.4f}"


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    node = PlayerNode()
    try:
        spin_until(node, lambda: node.done)
    finally:
        print(node.summary(), flush=True)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
