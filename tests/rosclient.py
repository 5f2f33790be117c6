"""A real rclpy client for tests: observes the env_node's topics and answers observations."""
from __future__ import annotations

import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import Image, Joy

from vkd_env.topics import ACTION_QOS, ACTION_TOPIC, EPISODE_SUB_QOS, EPISODE_TOPIC, OBS_SUB_QOS, OBS_TOPIC, stamp_to_ns


class Client:
    def __init__(self, name: str = "vkd_test_client"):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = Node(name, context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.observations: list[Image] = []  # one per stamp: a resent copy (same stamp) is counted in `copies`
        self.copies: dict[int, int] = {}
        self.episodes: list[dict] = []
        self.diagnostics: dict[str, dict] = {}
        self.node.create_subscription(Image, OBS_TOPIC, self._on_obs, OBS_SUB_QOS)  # keeps all
        self.node.create_subscription(DiagnosticArray, EPISODE_TOPIC, self._on_episode, EPISODE_SUB_QOS)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.actions = self.node.create_publisher(Joy, ACTION_TOPIC, ACTION_QOS)

    def _on_obs(self, msg: Image) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        self.copies[stamp] = self.copies.get(stamp, 0) + 1
        if self.copies[stamp] == 1:
            self.observations.append(msg)

    def _on_episode(self, msg):
        for s in msg.status:
            self.episodes.append({kv.key: kv.value for kv in s.values} | {"stamp": stamp_to_ns(msg.header.stamp)})

    def _on_diag(self, msg):
        for s in msg.status:
            self.diagnostics[s.name] = {kv.key: kv.value for kv in s.values}

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def spin_until(self, predicate, timeout: float = 20.0, what: str = "condition"):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return
            self.executor.spin_once(timeout_sec=0.01)
        raise AssertionError(f"timed out waiting for {what}")

    def answer(self, obs: Image, action: int, stamp=None, buttons=None) -> None:
        msg = Joy()
        msg.header.stamp = obs.header.stamp if stamp is None else stamp
        msg.buttons = [action] if buttons is None else buttons
        self.actions.publish(msg)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
