"""What a vkd KD bag holds: topics, types, QoS and the CDR encoding of each step part.

A KD bag is a rosbag2 directory (metadata.yaml version 9 + ``<name>_0.mcap``, profile ``ros2``,
schemas ``ros2msg``, messages ``cdr``, zstd chunks). Every part of one step is logged at the same
time stamp, the step's stamp (the ``header.stamp`` of its observation):

=======================  ==================================  =========================================
topic                    type                                content
=======================  ==================================  =========================================
``/vkd/observation``     ``sensor_msgs/msg/Image``           the stacked observation (8UC4, see env_node)
``/vkd/features``        ``std_msgs/msg/Float32MultiArray``  phi = f_T(o), 512 float32 (dim label ``phi``)
``/vkd/action``          ``sensor_msgs/msg/Joy``             teacher logits z^T (``axes``), a^T (``buttons[0]``)
``/vkd/transition``      ``sensor_msgs/msg/JointState``      names reward, terminated, truncated, episode, t
``/vkd/episode``         ``diagnostic_msgs/msg/DiagnosticArray``  one per finished episode (return, length, seed...)
``/vkd/frame``           ``sensor_msgs/msg/Image``           the step's newest frame (mono8 84x84: the observation's last
                                                             channel), for viewers (Foxglove, rviz); absent in older bags
=======================  ==================================  =========================================

Standard message types only. Provenance (teacher sha256, env id, renderer, seeds, versions, git
commit, command line) is in metadata.yaml ``custom_data``, in an MCAP metadata record ``vkd``, and
in ``vkd_provenance.json`` (written first, so a killed recording keeps it for ``vkd bag repair``).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

# Channel names inside the bag file, not the recorder's topics (those are relative, vkd_env.topics, and follow
# -r __ns:=...): a KD bag is one format whatever namespace it was recorded in, and rosbag2 names channels by
# fully qualified topic, so these are absolute.
OBS, FEATURES, ACTION, TRANSITION, EPISODE = ("/vkd/observation", "/vkd/features", "/vkd/action",
                                              "/vkd/transition", "/vkd/episode")
# The newest frame of each step's observation as a mono8 Image, so image viewers show the bag. A
# display topic: no reader of KD arrays needs it, and bags recorded before it was added lack it.
FRAME = "/vkd/frame"
TYPES = {
    OBS: "sensor_msgs/msg/Image",
    FEATURES: "std_msgs/msg/Float32MultiArray",
    ACTION: "sensor_msgs/msg/Joy",
    TRANSITION: "sensor_msgs/msg/JointState",
    EPISODE: "diagnostic_msgs/msg/DiagnosticArray",
    FRAME: "sensor_msgs/msg/Image",
}
STEP_TOPICS = (OBS, FEATURES, ACTION, TRANSITION)
TRANSITION_FIELDS = ["reward", "terminated", "truncated", "episode", "t"]
# rosbag2 v9 QoS entries (what the recorder offered): reliable, volatile, keep last
QOS = [{"history": 1, "depth": 100, "reliability": 1, "durability": 2,
        "deadline": {"sec": 9223372036, "nsec": 854775807}, "lifespan": {"sec": 9223372036, "nsec": 854775807},
        "liveliness": 1, "liveliness_lease_duration": {"sec": 9223372036, "nsec": 854775807},
        "avoid_ros_namespace_conventions": False}]


@lru_cache(maxsize=None)
def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def msgdef(typename: str) -> str:
    return typestore().generate_msgdef(typename, ros_version=2)[0]


def type_hash(typename: str) -> str:
    return typestore().hash_rihs01(typename)


def _header(ts, stamp_ns: int, frame_id: str = ""):
    T = ts.types
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000,
                                                                           nanosec=stamp_ns % 1_000_000_000),
                                    frame_id=frame_id)


def encode_features(phi: np.ndarray) -> bytes:
    ts = typestore()
    T = ts.types
    dim = T["std_msgs/msg/MultiArrayDimension"](label="phi", size=len(phi), stride=len(phi))
    msg = T["std_msgs/msg/Float32MultiArray"](layout=T["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0),
                                              data=np.ascontiguousarray(phi, dtype=np.float32))
    return bytes(ts.serialize_cdr(msg, TYPES[FEATURES]))


def encode_action(stamp_ns: int, logits: np.ndarray, action: int, frame_id: str = "teacher") -> bytes:
    ts = typestore()
    msg = ts.types["sensor_msgs/msg/Joy"](header=_header(ts, stamp_ns, frame_id),
                                          axes=np.ascontiguousarray(logits, dtype=np.float32),
                                          buttons=np.array([action], dtype=np.int32))
    return bytes(ts.serialize_cdr(msg, TYPES[ACTION]))


def encode_transition(stamp_ns: int, values: list[float]) -> bytes:
    ts = typestore()
    msg = ts.types["sensor_msgs/msg/JointState"](header=_header(ts, stamp_ns), name=TRANSITION_FIELDS,
                                                 position=np.asarray(values, dtype=np.float64),
                                                 velocity=np.zeros(0), effort=np.zeros(0))
    return bytes(ts.serialize_cdr(msg, TYPES[TRANSITION]))


def encode_frame(stamp_ns: int, frame: np.ndarray, frame_id: str = "") -> bytes:
    """One 84x84 grey frame (uint8 [H, W]) as a ``mono8`` ``sensor_msgs/Image`` (the ``/vkd/frame`` topic)."""
    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    if frame.ndim != 2:
        raise ValueError(f"a frame is uint8 [H, W], got shape {frame.shape}")
    ts = typestore()
    msg = ts.types["sensor_msgs/msg/Image"](header=_header(ts, stamp_ns, frame_id), height=frame.shape[0],
                                            width=frame.shape[1], encoding="mono8", is_bigendian=0,
                                            step=frame.shape[1], data=frame.reshape(-1))
    return bytes(ts.serialize_cdr(msg, TYPES[FRAME]))


def decode(data: bytes, topic: str):
    return typestore().deserialize_cdr(data, TYPES[topic])
