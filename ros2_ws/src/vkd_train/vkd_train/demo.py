"""``vkd demo``: the staged pipeline at small scale, as far as the project reaches today.

What exists runs for real (env_node served over ROS 2 in lockstep, driven by a client
process, and the fast renderer against the reference); what does not is named plainly.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time

STILL_MISSING = [
    ("teacher", "a shipped teacher checkpoint (models/teachers/)", "issue #5"),
    ("record", "record teacher episodes into an MCAP bag over ROS 2", "issue #6"),
    ("distill", "distil an Angle VQC head and a Classical D8 control", "issue #7"),
    ("deploy", "deploy each with env_node + head_node and compare returns", "issue #8"),
]

DRIVER = r"""
import sys, time, numpy as np, rclpy
from rclpy.node import Node
from sensor_msgs.msg import Image, Joy
from diagnostic_msgs.msg import DiagnosticArray
from vkd_env.env_node import OBS_QOS, ACTION_QOS, EPISODE_QOS
rclpy.init()
node = Node("vkd_demo_driver")
rng = np.random.default_rng(int(sys.argv[1]))
pub = node.create_publisher(Joy, "/vkd/action", ACTION_QOS)
results = []
def on_obs(msg):
    a = Joy(); a.header.stamp = msg.header.stamp; a.buttons = [int(rng.integers(2))]; pub.publish(a)
def on_episode(msg):
    kv = {k.key: k.value for k in msg.status[0].values}; results.append(kv)
    print(f"  episode {kv['episode']}: return {kv['return']} (seed {kv['seed']})", flush=True)
node.create_subscription(Image, "/vkd/observation", on_obs, OBS_QOS)
node.create_subscription(DiagnosticArray, "/vkd/episode", on_episode, EPISODE_QOS)
end = time.monotonic() + 60
while len(results) < int(sys.argv[2]) and time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.1)
sys.exit(0 if len(results) == int(sys.argv[2]) else 1)
"""


def run(args: argparse.Namespace) -> int:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
    ros2 = shutil.which("ros2") or os.path.join(os.path.dirname(sys.executable), "ros2")
    print("[1/2] env_node over ROS 2 (lockstep), driven by a random policy in another process:")
    start = time.monotonic()
    node = subprocess.Popen([ros2, "run", "vkd_env", "env_node", "--ros-args", "-p", "env:=cartpole",
                             "-p", f"seed:={args.seed}", "-p", "episodes:=3"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    driver = subprocess.run([sys.executable, "-c", DRIVER, str(args.seed), "3"], env=env, timeout=120)
    node.wait(timeout=30)
    ok = driver.returncode == 0 and node.returncode == 0
    print(f"  {'ok' if ok else 'FAILED'} in {time.monotonic() - start:.1f} s")
    print("[2/2] fast renderer vs gymnasium's reference:")
    from vkd_train.bench_render import measure

    for r in measure(300, args.seed):
        print(f"  {r['env']:9s} {r['fast_fps']:8.0f} frames/s vs {r['reference_fps']:5.0f} ({r['ratio']:.0f}x)")
    print("Still missing, so not run:")
    for name, what, issue in STILL_MISSING:
        print(f"  - {name:8s} {what}  [{issue}]")
    return 0 if ok else 1
