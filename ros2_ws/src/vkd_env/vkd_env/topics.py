"""The topic contract between vkd's nodes, in one place: topic and service names, their QoS
profiles, stamps, and the stacked observation's ``sensor_msgs/Image`` form.

``env_node``, ``head_node``, the recorder, the player and the tests all import it from here
(never from a node module). What each topic carries: ``docs/topics.md``.
"""
from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image

# Relative names (ROS convention): they resolve in the node's namespace, so ``-r __ns:=/robot1`` moves
# a node's whole contract to ``/robot1/vkd/...`` and ``-r vkd/action:=other`` remaps one topic. In the
# root namespace they are ``/vkd/observation`` and so on. ``/diagnostics`` stays absolute, as the
# diagnostics aggregator expects. Bags store the root names (``vkd_train.bags.schema``) whatever
# namespace the recorder ran in.
OBS_TOPIC, ACTION_TOPIC, EPISODE_TOPIC, RESET_SERVICE = "vkd/observation", "vkd/action", "vkd/episode", "vkd/reset"
TRANSITION_TOPIC = "vkd/transition"
# single camera-like frames (env_node publish:=frames, camera_node); their compressed form on IMAGE_TOPIC + "/compressed".
# Same QoS as observations (OBS_QOS / OBS_SUB_QOS): a late head still gets the frame it must answer.
IMAGE_TOPIC = "vkd/image"
COMPRESSED_SUFFIX = "/compressed"
TRANSITION_FIELDS = ["reward", "terminated", "truncated", "episode", "t"]
OBS_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Readers keep everything (KEEP_ALL): a burst of junk on a topic can neither push out the one real
# message nor be lost uncounted. Pacing still comes from the lockstep, not from queue depth.
ACTION_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL)
OBS_SUB_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# step results: a deep writer history, so an observer (recorder, monitor) lagging by a few seconds
# still gets every transition; readers keep all
EPISODE_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
EPISODE_SUB_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL)


def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def observation_to_image(obs: np.ndarray, stamp_ns: int, frame_id: str) -> Image:
    """[4, 84, 84] uint8 -> 8UC4 Image (channel k = frame k, oldest first)."""
    msg = Image()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(obs.shape[1]), int(obs.shape[2])
    msg.encoding = "8UC4"
    msg.is_bigendian = 0
    msg.step = msg.width * obs.shape[0]
    msg.data = np.ascontiguousarray(obs.transpose(1, 2, 0)).tobytes()
    return msg


def image_to_observation(msg: Image) -> np.ndarray:
    """8UC4 84x84 Image -> [4, 84, 84] uint8; ValueError naming the problem otherwise."""
    if msg.encoding != "8UC4":
        raise ValueError(f"encoding {msg.encoding!r}, expected '8UC4'")
    if (msg.height, msg.width) != (84, 84):
        raise ValueError(f"size {msg.height}x{msg.width}, expected 84x84")
    if msg.step != 336 or len(msg.data) != 84 * 336:
        raise ValueError(f"data length {len(msg.data)} (step {msg.step}), expected 28224 (step 336)")
    return np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(84, 84, 4).transpose(2, 0, 1)
