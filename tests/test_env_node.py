"""env_node as a real process, driven by a real rclpy client: lockstep semantics and rejections."""
from __future__ import annotations

import signal
import sys
from pathlib import Path

import numpy as np
import pytest

from rosclient import Client
from vkd_env.topics import image_to_observation, stamp_to_ns
from vkd_env.envs import PixelEnv

pytestmark = [pytest.mark.ros, pytest.mark.slow]

ROS2 = str(Path(sys.executable).parent / "ros2")


@pytest.fixture
def client():
    c = Client()
    yield c
    c.close()


def start_env_node(procs, *params):
    args = [ROS2, "run", "vkd_env", "env_node", "--ros-args", "-p", "resend_s:=60.0"]  # no resend unless asked
    for p in params:
        args += ["-p", p]
    return procs.start(args)


def test_lockstep_steps_exactly_once_per_valid_action_and_matches_in_process(procs, client):
    node = start_env_node(procs, "env:=cartpole", "seed:=5", "episodes:=2")
    client.spin_until(lambda: client.observations, what="first observation")
    ref = PixelEnv("cartpole")
    ref_obs, _ = ref.reset(seed=5)
    rng = np.random.default_rng(0)
    answered, ref_returns, ref_ret, episode = 0, [], 0.0, 0
    while len(client.episodes) < 2:
        obs_msg = client.observations[-1]
        np.testing.assert_array_equal(image_to_observation(obs_msg), ref_obs)
        a = int(rng.integers(2))
        client.answer(obs_msg, a)
        answered += 1
        ref_obs, r, term, trunc, _ = ref.step(a)
        ref_ret += r
        if term or trunc:
            ref_returns.append(ref_ret)
            episode += 1
            ref_ret = 0.0
            ref_obs, _ = ref.reset(seed=5 + episode)
        want_obs = answered + 1 - (1 if len(ref_returns) == 2 else 0)
        client.spin_until(lambda: len(client.observations) == want_obs and len(client.episodes) == len(ref_returns),
                          what=f"observation {want_obs}")
        client.spin(0.002)
        assert len(client.observations) == want_obs  # never more than one step per action
    stamps = [stamp_to_ns(m.header.stamp) for m in client.observations]
    assert stamps == sorted(set(stamps))
    assert [float(e["return"]) for e in client.episodes] == ref_returns
    assert [int(e["seed"]) for e in client.episodes] == [5, 6]
    assert all(e["terminated"] in ("true", "false") for e in client.episodes)
    assert node.wait(timeout=20) == 0  # episodes:=2 -> it exits cleanly when done


def test_a_new_action_writer_gets_the_pending_observation_again_once(procs, client):
    """DDS matches the two directions of a pair separately: a policy can hear the observation and answer
    before the env's reader has matched its writer, and that answer reaches no one (seen under load: the
    loop then waited ``resend_s``). So when a new action writer matches while an observation is pending,
    the env sends it again once, shortly after, if it is still unanswered; counted as ``rematched``."""
    from sensor_msgs.msg import Joy
    from vkd_env.topics import ACTION_QOS, ACTION_TOPIC

    start_env_node(procs, "env:=acrobot", "seed:=1")  # resend_s 60: no timed resend in this test
    client.spin_until(lambda: client.observations, what="first observation")
    first = client.observations[-1]
    stamp = stamp_to_ns(first.header.stamp)
    client.spin(1.5)  # the copy for the client's own writer, if it matched after the observation, is out
    copies = client.copies[stamp]
    late = client.node.create_publisher(Joy, ACTION_TOPIC, ACTION_QOS)
    client.spin_until(lambda: client.copies[stamp] == copies + 1, timeout=15,
                      what="the observation sent again after the new writer matched")
    client.spin(1.5)
    assert client.copies[stamp] == copies + 1, "more than one copy for one new writer"
    answer = Joy(buttons=[1])
    answer.header.stamp = first.header.stamp
    late.publish(answer)
    client.spin_until(lambda: len(client.observations) == 2, timeout=10, what="the step")
    client.spin_until(lambda: client.diagnostics.get("vkd/env_node", {}).get("steps") == "1", timeout=5,
                      what="diagnostics after the step")
    d = client.diagnostics["vkd/env_node"]
    assert (d["resent"], d["duplicate"], d["stale"]) == ("0", "0", "0") and int(d["rematched"]) >= 1, d


def test_stale_out_of_range_and_malformed_actions_are_rejected_and_counted(procs, client):
    node = start_env_node(procs, "env:=acrobot", "seed:=1")
    client.spin_until(lambda: client.observations, what="first observation")
    first = client.observations[-1]
    client.answer(first, 1)
    client.spin_until(lambda: len(client.observations) == 2, what="second observation")
    second = client.observations[-1]
    client.answer(first, 1)                 # stale: answers an old observation
    client.answer(second, 7)                # out of range (3 actions)
    client.answer(second, 0, buttons=[])    # malformed
    client.answer(second, 0, buttons=[1, 2])
    client.spin(1.0)
    assert len(client.observations) == 2, "a rejected action must not advance the env"
    client.spin_until(lambda: client.diagnostics.get("vkd/env_node", {}).get("malformed") == "2", timeout=5,
                      what="diagnostics with the rejections")
    d = client.diagnostics["vkd/env_node"]
    assert (d["stale"], d["out_of_range"], d["malformed"], d["steps"]) == ("1", "1", "2", "1")
    assert node.poll() is None
    client.answer(second, 2)  # and it still serves
    client.spin_until(lambda: len(client.observations) == 3, what="third observation")
    node.send_signal(signal.SIGTERM)
    out = procs.output(node, timeout=20)
    assert node.returncode == 0, out
    assert "Traceback" not in out and "rejected action (stale" in out


def test_realtime_mode_steps_on_its_own_holding_the_last_action(procs, client):
    start_env_node(procs, "env:=cartpole", "mode:=realtime", "rate_hz:=100.0")
    client.spin_until(lambda: len(client.observations) >= 20, what="20 realtime steps without any action")
    client.spin_until(lambda: "vkd/env_node" in client.diagnostics, timeout=5, what="diagnostics")
    assert "missed_deadlines" in client.diagnostics["vkd/env_node"]


def test_reset_service_abandons_the_episode_and_reports_it(procs, client):
    from std_srvs.srv import Trigger

    start_env_node(procs, "env:=cartpole", "seed:=3")
    client.spin_until(lambda: client.observations, what="first observation")
    client.answer(client.observations[-1], 0)
    client.spin_until(lambda: len(client.observations) == 2, what="second observation")
    reset = client.node.create_client(Trigger, "/vkd/reset")
    assert reset.wait_for_service(timeout_sec=10)
    future = reset.call_async(Trigger.Request())
    client.spin_until(future.done, what="reset answer")
    assert future.result().success
    client.spin_until(lambda: client.episodes and len(client.observations) == 3, what="aborted episode + new obs")
    assert client.episodes[-1]["aborted"] == "true" and client.episodes[-1]["length"] == "1"
    obs, _ = PixelEnv("cartpole").reset(seed=4)  # the next episode's seed
    np.testing.assert_array_equal(image_to_observation(client.observations[-1]), obs)
