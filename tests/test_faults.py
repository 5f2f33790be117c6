"""The loop under faults, with real processes: head swaps, kills, restarts, and junk messages.

Every test compares whole episodes step by step (observation hash, logits, action, reward) with an
in-process trace of the same frame-dependent policy, and reads the env's own counters of what it
refused: ``stale`` (an action whose stamp answers no pending observation), ``duplicate`` (a second
answer to the step just applied), ``resent`` (the pending observation published again) and the
pause it waited. Outside the resend test ``resend_s`` is large, so no counter moves by itself.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from sensor_msgs.msg import Image, JointState, Joy

from models import make_models
from steptrace import StepTrace, assert_same_steps
from vkd_env.topics import observation_to_image
from vkd_policy import load_policy
from vkd_train.launch.ros_eval import RosLoop
from vkd_train.learn.evaluation import trace

ROS2 = str(Path(sys.executable).parent / "ros2")
QUIET = {"resend_s": 60.0}  # no resend, hence no duplicate, unless a test asks for it
pytestmark = [pytest.mark.ros, pytest.mark.slow]


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    return make_models(tmp_path_factory.mktemp("home"), env="acrobot", heads=("d8", "amplitude"))


def _loop(home, monkeypatch, head="d8", seed=0, **env_params):
    monkeypatch.setenv("VKD_HOME", str(home))
    return RosLoop("acrobot", head, home / "models/teachers/acrobot_seed0.pt", None, seed=seed, episodes=0,
                   attach=StepTrace, env_params=QUIET | env_params)


def _policy(home, head):
    return load_policy(home / f"models/heads/acrobot_seed0_{head}.pt", teacher=home / "models/teachers/acrobot_seed0.pt")


def _env_counts(loop) -> dict:
    """The env's newest /diagnostics counters (published at 1 Hz), as numbers."""
    before = loop.diagnostics.get("vkd/env_node", {}).get("steps")
    loop.spin_until(lambda: loop.diagnostics.get("vkd/env_node", {}).get("steps") != before, 10, "fresh diagnostics")
    d = loop.diagnostics["vkd/env_node"]
    return {k: float(d[k]) for k in ("steps", "stale", "duplicate", "resent", "rematched", "pauses", "longest_pause_s",
                                     "malformed")}


def _complete_episodes(loop, at_least: int) -> range:
    """Wait for ``at_least`` finished episodes the listener saw whole; the episodes to compare."""
    first = loop.first_episode
    loop.spin_until(lambda: len([e for e in loop.episodes if int(e["episode"]) >= first]) >= at_least, 240,
                    f"{at_least} episodes")
    done = sorted(int(e["episode"]) for e in loop.episodes)
    episodes = range(first, done[-1] + 1)
    n = sum(int(e["length"]) for e in loop.episodes if int(e["episode"]) in episodes)
    loop.spin_until(lambda: loop.attached.count(episodes) >= n, 120, "every transition")
    # the answers travel apart from the transitions (one writer, in order): wait for the last step's
    loop.spin_until(lambda: loop.attached.last_answered(episodes), 10, "the last step's answer")
    return episodes


class Switching:
    """In process: ``heads[0]`` answers the steps before ``at[0]``, then ``heads[1]`` until ``at[1]``, ... (head
    swaps at those step indices)."""

    def __init__(self, heads, at):
        self.heads, self.at, self.calls = heads, at, 0

    def logits(self, obs):
        k = sum(self.calls >= a for a in self.at)
        self.calls += 1
        return self.heads[k].logits(obs)


def _swaps(steps: list[dict]) -> list[int]:
    """Indices of the steps answered by another head than the step before."""
    return [i for i in range(1, len(steps)) if steps[i]["head"] != steps[i - 1]["head"]]


def test_head_swapped_mid_episode_every_step_is_the_old_head_s_then_the_new_one_s(home, monkeypatch):
    """``ros2 param set head`` while the loop runs: every step is answered by the head set at that moment, none
    lost or doubled. A swap lands where the set does; should it land on an episode's first step, the head is set
    back and again (at most four sets) until one lands mid-episode."""
    loop = _loop(home, monkeypatch)
    seen = lambda: loop.attached.count(range(loop.first_episode, 10**6))  # noqa: E731  (cheap: a spin predicate)
    episodes_seen = lambda: len([k for k in loop.attached.per_episode if k >= loop.first_episode])  # noqa: E731
    try:
        loop.spin_until(lambda: seen() >= 40, 60, "40 steps of a whole episode")
        before = _env_counts(loop)
        for name in ("amplitude", "d8", "amplitude", "d8"):
            setter = subprocess.Popen([ROS2, "param", "set", "/head_node", "head", name, "--timeout", "20"],
                                      env=loop.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            loop.spin_until(lambda: setter.poll() is not None, 60, "ros2 param set")  # keep observing meanwhile
            assert setter.returncode == 0, setter.stdout.read()
            swap_seen = seen()
            loop.spin_until(lambda: seen() >= swap_seen + 60, 60, "60 more steps")
            so_far = loop.attached.steps(range(loop.first_episode, 10**6))
            if any(so_far[i]["t"] > 0 for i in _swaps(so_far)):
                break
        episodes = _complete_episodes(loop, episodes_seen() + 1)
        got = loop.attached.steps(episodes)
        counts = _env_counts(loop)
    finally:
        loop.close()
    heads = [s["head"] for s in got]
    swaps = _swaps(got)
    order = [heads[0]] + [heads[i] for i in swaps]
    assert swaps and order == ["d8", "amplitude", "d8", "amplitude", "d8"][:len(order)], order  # each set, in turn
    assert any(got[i]["t"] > 0 for i in swaps), [got[i]["t"] for i in swaps]  # a swap happened mid-episode
    policies = {"d8": _policy(home, "d8"), "amplitude": _policy(home, "amplitude")}
    want = trace(Switching([policies[h] for h in order], swaps), "acrobot", len(episodes), seed=0, first=episodes.start)
    assert_same_steps(got, want)  # not one step lost, doubled, or answered by the other head
    assert [counts[k] - before[k] for k in ("stale", "duplicate", "resent", "rematched")] == [0, 0, 0, 0]


def test_head_node_killed_and_restarted_the_env_waits_reports_the_pause_and_continues(home, monkeypatch):
    loop = _loop(home, monkeypatch, resend_s=0.5)
    arrivals: list[float] = []
    # when each step arrives here: the pause as this listener saw it
    loop.node.create_subscription(JointState, "/vkd/transition", lambda m: arrivals.append(time.monotonic()), 1000)
    seen = lambda: loop.attached.count(range(loop.first_episode, 10**6))  # noqa: E731  (cheap: a spin predicate)
    episodes_seen = lambda: len([k for k in loop.attached.per_episode if k >= loop.first_episode])  # noqa: E731
    try:
        loop.spin_until(lambda: seen() >= 30, 60, "30 steps of a whole episode")
        before = _env_counts(loop)
        loop.kill(loop.head, signal.SIGKILL)  # the node itself, not only `ros2 run`
        loop.head.wait(timeout=10)
        killed_at = time.monotonic()
        deadline = killed_at + 3.0
        while time.monotonic() < deadline:
            loop.executor.spin_once(timeout_sec=0.05)
        frozen = len(loop.attached.transitions)
        last_before = max(t for t in arrivals if t <= killed_at + 0.5)  # an action already on the wire may land
        assert not [t for t in arrivals if t > killed_at + 0.5], "the env advanced without a policy"
        answered = len(loop.attached.actions)
        loop.head = loop.start_head()
        loop.spin_until(lambda: len(loop.attached.transitions) >= frozen + 30, 90, "30 steps after the restart")
        # the listener discovers the new head a while after the env does (seconds on a busy machine): wait
        # until it has seen 30 of its answers, so the logits after the restart are checked too
        loop.spin_until(lambda: len(loop.attached.actions) >= answered + 30, 90, "30 answers of the new head seen here")
        absence = min(t for t in arrivals if t > killed_at + 0.5) - last_before
        episodes = _complete_episodes(loop, episodes_seen() + 1)
        got = loop.attached.steps(episodes)
        after = _env_counts(loop)
    finally:
        loop.close()
    # the pause itself: one more pause, at least as long as the head was away (less the two hops)
    assert after["pauses"] >= before["pauses"] + 1
    assert after["longest_pause_s"] >= max(before["longest_pause_s"], absence - 0.5) > 2.5, (before, after, absence)
    # the pending observation went out again every resend_s while nobody answered (its watchdog ticks
    # every 0.25 s, so a resend comes 0.5 to 0.75 s after the previous one; none at all is the failure)
    assert after["resent"] - before["resent"] >= int(absence / 0.75) - 1 >= 3, (before, after, absence)
    # copies the restarted head answered twice are counted, and never applied: every stale answer was one
    # (a copy is a resend, or the one resend after the new head's writer matched)
    assert after["stale"] - before["stale"] == after["duplicate"] - before["duplicate"] <= (
        after["resent"] - before["resent"] + after["rematched"] - before["rematched"])
    # the restarted head answers before this listener has discovered it: its first answers (and only
    # those, one unbroken run from the step pending at the kill) are unseen here; for them the action the
    # env applied is still checked against the in-process one, only the logits cannot be
    unseen = [k for k, s in enumerate(got) if s["action"] is None]
    assert unseen == list(range(unseen[0], unseen[0] + len(unseen))) if unseen else True, unseen
    assert len(got) - (unseen[-1] + 1 if unseen else 0) >= 30, "fewer than 30 steps after the restart had logits seen"
    # a lagging listener can miss a stacked observation (depth-1 writer, seen once in 16 min of a full run
    # after the restart): that step is still checked on its logits and applied action, which the head
    # computed from the observation it did receive
    assert_same_steps(got, trace(_policy(home, "d8"), "acrobot", len(episodes), seed=0, first=episodes.start),
                      unseen=len(unseen), observations_optional=True)
    # at least half of them seen (and so equal): steptrace's floor, set from the misses measured with a core
    # busy (16 % in one run); 90 % here was tighter than the depth-1 writer this listener follows allows
    assert sum(s["obs_sha256"] is not None for s in got) >= 0.5 * len(got)


def test_env_node_restarted_head_node_keeps_serving(home, monkeypatch):
    loop = _loop(home, monkeypatch)
    try:
        loop.spin_until(lambda: len(loop.attached.transitions) >= 30, 60, "30 steps")
        loop.env_proc.send_signal(signal.SIGINT)
        assert loop.env_proc.wait(timeout=20) == 0
        served = sum(len(a) for a in loop.attached.actions.values())
        loop.env_proc = loop.start_env()
        loop.spin_until(lambda: sum(len(a) for a in loop.attached.actions.values()) >= served + 30, 90,
                        "actions for the new env_node")
        assert loop.head.poll() is None
        counts = _env_counts(loop)
    finally:
        loop.close()
    assert counts["stale"] == 0  # the new env never saw an answer to the old one's observations


def test_1000_malformed_messages_and_foreign_frames_change_no_step(home, monkeypatch):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    loop = _loop(home, monkeypatch, seed=7)
    try:
        deep = dict(depth=2000, reliability=ReliabilityPolicy.RELIABLE)  # the injector itself must not drop any
        junk_obs = loop.node.create_publisher(Image, "/vkd/observation",
                                              QoSProfile(**deep, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        junk_act = loop.node.create_publisher(Joy, "/vkd/action", QoSProfile(**deep))
        loop.spin_until(lambda: "vkd/head_node" in loop.diagnostics, 30, "head diagnostics")
        # a volatile writer's messages before discovery completes reach no one: wait for both readers
        loop.spin_until(lambda: junk_obs.get_subscription_count() >= 1 and junk_act.get_subscription_count() >= 1,
                        30, "the nodes to discover the injector")
        loop.spin_until(lambda: loop.attached.count(range(loop.first_episode, 10**6)) >= 10, 60, "a whole episode under way")
        before = _env_counts(loop)
        rng = np.random.default_rng(0)
        for k in range(1000):
            junk_obs.publish(Image(encoding="rgb8", height=84, width=84, step=252, data=bytes(10)))
            bad = Joy()
            bad.buttons = [] if k % 2 else [1, 2]
            junk_act.publish(bad)
            if k % 10 == 0:  # a foreign, well-formed frame: the head answers it, the env refuses the answer
                frame = rng.integers(0, 256, (4, 84, 84), dtype=np.uint8)
                junk_obs.publish(observation_to_image(frame, 10**9 + k, "foreign/0/0"))
                stale = Joy()
                stale.header.stamp.sec, stale.buttons = 1 + k, [0]  # answers no observation of the env
                junk_act.publish(stale)
            loop.executor.spin_once(timeout_sec=0.002)  # paced: an unpaced burst is lost by any KEEP_LAST reader

        def counts():
            return (loop.diagnostics.get("vkd/head_node", {}).get("malformed"),
                    loop.diagnostics.get("vkd/env_node", {}).get("malformed"),
                    loop.diagnostics.get("vkd/env_node", {}).get("stale"))

        try:  # 100 foreign frames answered + 100 stale actions
            loop.spin_until(lambda: counts() == ("1000", "1000", str(int(before["stale"]) + 200)), 30,
                            "the nodes to count what they refused")
        except Exception as error:
            raise AssertionError(f"(head malformed, env malformed, env stale) = {counts()}") from error
        # every episode that overlapped the junk, plus one, is step for step what it is without junk
        episodes = _complete_episodes(loop, len(loop.episodes) + 1)
        assert loop.env_proc.poll() is None and loop.head.poll() is None
        got = loop.attached.steps(episodes)
        final = _env_counts(loop)
    finally:
        loop.close()
    assert final["duplicate"] - before["duplicate"] == 0 and final["stale"] - before["stale"] == 200
    assert_same_steps(got, trace(_policy(home, "d8"), "acrobot", len(episodes), seed=7, first=episodes.start))
