"""Real rclpy publish/subscribe between two processes over Fast DDS on loopback."""
from __future__ import annotations

import json

import pytest

pytestmark = [pytest.mark.ros]

PUBLISHER = r"""
import sys, time, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("vkd_test_pub")
pub = node.create_publisher(String, "/vkd_test/chatter", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL))
deadline = time.monotonic() + 20
while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.05)
for i in range(50):
    pub.publish(String(data=f"msg {i}"))
    time.sleep(0.005)
# keep the writer alive until the reader has everything (reliable delivery needs both ends up)
end = time.monotonic() + 3
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
"""

SUBSCRIBER = r"""
import json, time, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node("vkd_test_sub")
got = []
node.create_subscription(String, "/vkd_test/chatter", lambda m: got.append(m.data), QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL))
deadline = time.monotonic() + 25
while len(got) < 50 and time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.05)
print(json.dumps(got))
"""


def test_messages_cross_between_two_processes(procs):
    sub = procs.python(SUBSCRIBER)
    pub = procs.python(PUBLISHER)
    out = procs.output(sub, timeout=60)
    pub.wait(timeout=30)
    received = json.loads(out.strip().splitlines()[-1])
    assert received == [f"msg {i}" for i in range(50)]
