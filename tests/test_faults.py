"""The loop under faults, with real processes: head swaps, kills, restarts, and junk messages."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sensor_msgs.msg import Image, JointState, Joy

from models import make_models
from vkd_env.topics import ACTION_QOS, EPISODE_SUB_QOS, stamp_to_ns
from vkd_policy import load_policy
from vkd_train.learn.evaluation import evaluate
from vkd_train.launch.ros_eval import RosLoop

ROS2 = str(Path(sys.executable).parent / "ros2")


class Watch:
    """Counts what crosses the loop: actions (with the head that sent them) and transitions."""

    def __init__(self, loop: RosLoop):
        self.loop = loop
        self.actions: list[tuple[int, str]] = []
        self.transitions: list[tuple[int, int, int]] = []  # (stamp, episode, t)
        loop.node.create_subscription(Joy, "/vkd/action", lambda m: self.actions.append(
            (stamp_to_ns(m.header.stamp), m.header.frame_id)), ACTION_QOS)
        loop.node.create_subscription(JointState, "/vkd/transition", lambda m: self.transitions.append(
            (stamp_to_ns(m.header.stamp), int(m.position[3]), int(m.position[4]))), EPISODE_SUB_QOS)

    def steps(self) -> int:
        return len(self.transitions)

    def check_no_step_lost_or_doubled(self) -> None:
        stamps = [s for s, _, _ in self.transitions]
        assert len(stamps) == len(set(stamps)), "a step was applied twice"
        by_episode: dict[int, list[int]] = {}
        for _, e, t in self.transitions:
            by_episode.setdefault(e, []).append(t)
        for e, ts in by_episode.items():  # the watcher may join after the loop started: from its first step on
            assert ts == list(range(ts[0], ts[0] + len(ts))), f"episode {e}: steps {ts[:5]}... not contiguous"


@pytest.fixture
def home(tmp_path):
    return make_models(tmp_path, env="acrobot", heads=("d8", "amplitude"))


def _spin_for(loop: RosLoop, seconds: float) -> None:
    """Keep the listener spinning for a while (not ``loop.spin_until``: it stops at a killed node)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        loop.executor.spin_once(timeout_sec=0.05)


def _loop(home, head="d8", episodes=0, seed=0):
    os.environ["VKD_HOME"] = str(home)
    return RosLoop("acrobot", head, home / "models/teachers/acrobot_seed0.pt", None, seed=seed, episodes=episodes)


@pytest.mark.slow
def test_head_swapped_mid_episode_loses_and_doubles_no_step(home):
    loop = _loop(home)
    watch = Watch(loop)
    try:
        loop.spin_until(lambda: watch.steps() >= 100, 60, "100 steps")
        setter = subprocess.Popen([ROS2, "param", "set", "/head_node", "head", "amplitude", "--timeout", "20"],
                                  env=loop.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        loop.spin_until(lambda: setter.poll() is not None, 60, "ros2 param set")  # keep observing meanwhile
        assert setter.returncode == 0, setter.stdout.read()
        before = watch.steps()
        loop.spin_until(lambda: watch.steps() >= before + 100, 60, "100 more steps")
        heads = [h for _, h in watch.actions]
        swap = heads.index("amplitude")
        assert set(heads[:swap]) == {"d8"} and set(heads[swap:]) == {"amplitude"}
        t_at = {s: (e, t) for s, e, t in watch.transitions}
        assert t_at[watch.actions[swap][0]][1] > 0  # the swap happened mid-episode
        watch.check_no_step_lost_or_doubled()
        loop.spin_until(lambda: "vkd/env_node" in loop.diagnostics, 5, "diagnostics")
        assert loop.diagnostics["vkd/env_node"]["stale"] == "0"
    finally:
        loop.close()


@pytest.mark.slow
def test_head_node_killed_and_restarted_the_env_waits_and_continues(home):
    loop = _loop(home)
    watch = Watch(loop)
    try:
        loop.spin_until(lambda: watch.steps() >= 50, 60, "50 steps")
        loop.kill(loop.head, signal.SIGKILL)  # the node itself, not only `ros2 run`
        loop.head.wait(timeout=10)
        _spin_for(loop, 0.5)  # an action already on the wire may still land
        frozen = watch.steps()
        _spin_for(loop, 2.0)
        assert watch.steps() == frozen, "the env advanced without a policy"
        loop.head = loop.start_head()
        loop.spin_until(lambda: watch.steps() >= frozen + 50, 90, "50 steps after the restart")
        watch.check_no_step_lost_or_doubled()
        # the policy was away > 2.5 s: the env reports a pause at least that long (its start-up wait is shorter)
        loop.spin_until(lambda: float(loop.diagnostics.get("vkd/env_node", {}).get("longest_pause_s", 0)) >= 2.5, 10,
                        "a pause report of the head's absence")
        assert int(loop.diagnostics["vkd/env_node"]["pauses"]) >= 1
    finally:
        loop.close()


@pytest.mark.slow
def test_env_node_restarted_head_node_keeps_serving(home):
    loop = _loop(home)
    watch = Watch(loop)
    try:
        loop.spin_until(lambda: watch.steps() >= 30, 60, "30 steps")
        loop.env_proc.send_signal(signal.SIGINT)
        assert loop.env_proc.wait(timeout=20) == 0
        served = len(watch.actions)
        loop.env_proc = loop.start_env()
        loop.spin_until(lambda: len(watch.actions) >= served + 30, 90, "actions for the new env_node")
        assert loop.head.poll() is None
    finally:
        loop.close()


@pytest.mark.slow
def test_1000_malformed_messages_change_nothing(home):
    loop = _loop(home, episodes=0, seed=7)
    try:
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        deep = dict(depth=1000, reliability=ReliabilityPolicy.RELIABLE)  # the injector itself must not drop any
        junk_obs = loop.node.create_publisher(Image, "/vkd/observation",
                                              QoSProfile(**deep, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        junk_act = loop.node.create_publisher(Joy, "/vkd/action", QoSProfile(**deep))
        loop.spin_until(lambda: "vkd/head_node" in loop.diagnostics, 30, "head diagnostics")
        # a volatile writer's messages before discovery completes reach no one: wait for both readers
        loop.spin_until(lambda: junk_obs.get_subscription_count() >= 1 and junk_act.get_subscription_count() >= 1,
                        30, "the nodes to discover the injector")
        for k in range(1000):
            img = Image(encoding="rgb8", height=84, width=84, step=252, data=bytes(10))
            junk_obs.publish(img)
            bad = Joy()
            bad.buttons = [] if k % 2 else [1, 2]
            junk_act.publish(bad)
            loop.executor.spin_once(timeout_sec=0.002)  # paced: an unpaced burst is lost by any KEEP_LAST reader

        def counts():
            return (loop.diagnostics.get("vkd/head_node", {}).get("malformed"),
                    loop.diagnostics.get("vkd/env_node", {}).get("malformed"))

        try:
            loop.spin_until(lambda: counts() == ("1000", "1000"), 30, "both nodes to count 1000 malformed messages")
        except Exception as error:
            raise AssertionError(f"malformed counts (head, env) = {counts()}") from error
        # every episode that overlapped the junk, plus one, must be exactly what it is without junk
        compare = len(loop.episodes) + 1
        loop.spin_until(lambda: len(loop.episodes) >= compare, 120, f"{compare} episodes")
        assert loop.env_proc.poll() is None and loop.head.poll() is None
        returns = [float(e["return"]) for e in sorted(loop.episodes, key=lambda e: int(e["episode"]))][:compare]
    finally:
        loop.close()
    policy = load_policy(home / "models/heads/acrobot_seed0_d8.pt", teacher=home / "models/teachers/acrobot_seed0.pt")
    assert returns == evaluate(policy.act, "acrobot", episodes=compare, seed=7)["returns"]
