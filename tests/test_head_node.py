"""head_node as a real process: actions stamped like their observations, logits equal to the
in-process policy, runtime head swaps between frames, refusals, and malformed input."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, Joy

from models import make_models
from rosclient import Client
from vkd_env.topics import ACTION_QOS, observation_to_image, stamp_to_ns
from vkd_policy import load_policy

pytestmark = [pytest.mark.ros]

ROS2 = str(Path(sys.executable).parent / "ros2")


class HeadClient(Client):
    """Publishes observations, collects the head's actions."""

    def __init__(self):
        super().__init__("vkd_test_head_client")
        # deep enough for every burst a test sends (the env's own writer keeps one: it sends one at a time)
        self.obs_pub = self.node.create_publisher(Image, "/vkd/observation", QoSProfile(
            depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.answers: list[Joy] = []
        self.node.create_subscription(Joy, "/vkd/action", self.answers.append, ACTION_QOS)

    def ask(self, obs: np.ndarray, stamp_ns: int, timeout: float = 20.0) -> Joy:
        before = len(self.answers)
        self.obs_pub.publish(observation_to_image(obs, stamp_ns, "test"))
        self.spin_until(lambda: len(self.answers) > before, timeout=timeout, what=f"answer to {stamp_ns}")
        return self.answers[-1]


@pytest.fixture
def home(tmp_path):
    return make_models(tmp_path, heads=("d8", "amplitude"))


def start_head(procs, home, head):
    env = dict(os.environ, VKD_HOME=str(home))
    return procs.start([ROS2, "run", "vkd_policy", "head_node", "--ros-args", "-p", f"head:={head}"], env=env)


def param_set(name, value, home):
    return subprocess.run([ROS2, "param", "set", "/head_node", name, value, "--timeout", "20"],
                          capture_output=True, text=True, timeout=60, env=dict(os.environ, VKD_HOME=str(home)))


@pytest.mark.slow
def test_actions_answer_observations_and_swaps_happen_between_frames(procs, home):
    node = start_head(procs, home, "d8")
    client = HeadClient()
    try:
        rng = np.random.default_rng(0)
        obs = [rng.integers(0, 256, (4, 84, 84), dtype=np.uint8) for _ in range(6)]
        teacher = home / "models/teachers/cartpole_seed0.pt"
        ref = {h: load_policy(home / f"models/heads/cartpole_seed0_{h}.pt", teacher=teacher) for h in ("d8", "amplitude")}
        # first answer may wait for discovery and loading
        a = client.ask(obs[0], 1_000, timeout=30)
        assert stamp_to_ns(a.header.stamp) == 1_000 and a.header.frame_id == "d8"
        np.testing.assert_allclose(a.axes, ref["d8"].logits(obs[0])[0], rtol=1e-5, atol=1e-5)
        assert list(a.buttons) == [int(ref["d8"].act(obs[0])[0])]
        for k in (1, 2):
            assert client.ask(obs[k], 1_000 + k).header.frame_id == "d8"
        done = param_set("head", "amplitude", home)
        assert done.returncode == 0, done.stdout + done.stderr
        for k in (3, 4):
            a = client.ask(obs[k], 1_000 + k)
            assert a.header.frame_id == "amplitude"
            np.testing.assert_allclose(a.axes, ref["amplitude"].logits(obs[k])[0], rtol=1e-5, atol=1e-5)
        refused = param_set("head", "angle", home)  # no angle checkpoint in this home
        assert refused.returncode == 1 and "missing head checkpoint" in refused.stdout
        assert param_set("head", "bogus", home).returncode == 1
        assert client.ask(obs[5], 1_005).header.frame_id == "amplitude"  # the old head keeps serving
        client.spin(0.3)
        stamps = [stamp_to_ns(m.header.stamp) for m in client.answers]
        assert stamps == [1_000 + k for k in range(6)]  # one answer per frame: none dropped, none doubled
    finally:
        client.close()
    assert node.poll() is None


@pytest.mark.slow
def test_malformed_observations_are_counted_and_get_no_action(procs, home):
    node = start_head(procs, home, "d8")
    client = HeadClient()
    diag = {}
    client.node.create_subscription(DiagnosticArray, "/diagnostics",
                                    lambda m: diag.update({s.name: {kv.key: kv.value for kv in s.values} for s in m.status}), 10)
    try:
        good = np.zeros((4, 84, 84), dtype=np.uint8)
        client.ask(good, 5, timeout=30)
        bad_encoding = observation_to_image(good, 6, "x")
        bad_encoding.encoding = "rgb8"
        bad_size = observation_to_image(good, 7, "x")
        bad_size.height = 42
        bad_length = observation_to_image(good, 8, "x")
        bad_length.data = bad_length.data[:100]
        for msg in (bad_encoding, bad_size, bad_length, bad_encoding):
            client.obs_pub.publish(msg)
        client.spin_until(lambda: diag.get("vkd/head_node", {}).get("malformed") == "4", timeout=10, what="malformed counts")
        d = diag["vkd/head_node"]
        assert (d["malformed_encoding"], d["malformed_size"], d["malformed_data_length"]) == ("2", "1", "1")
        assert len(client.answers) == 1 and "latency_p99_ms" in d
        assert client.ask(good, 9).header.frame_id == "d8"  # still serving
    finally:
        client.close()
    assert node.poll() is None
