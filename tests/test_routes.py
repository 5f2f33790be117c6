"""Same actions on every route: env_node + head_node over ROS with camera-like frames give, step by
step, what in-process evaluation gives on the env's own stacked observations.

env_node publishes ``both`` (its stacked observation, which this listener hashes, and the frame with
the same stamp); head_node reads only the frames (``input:=frames``) and stacks them with the
checkpoint's contract. Each of the six shipped policies (the teacher and the five distilled heads
users deploy; bang-bang Acrobot policies whose action flips with the frames) drives a whole episode
on each frames route (full-size rgb8, mono8 84x84, PNG-compressed): 18 (head, route) pairs, one
env_node + head_node per route with the head swapped between episodes.
``tests/test_head_frames.py`` puts every route through one head frame by frame.
"""
from __future__ import annotations

import pytest

from steptrace import StepTrace, action_shares, assert_same_steps, whole_episodes
from vkd_policy import load_policy, paths
from vkd_train.launch.ros_eval import RosLoop
from vkd_train.learn.evaluation import trace

pytestmark = [pytest.mark.ros, pytest.mark.slow]

ENV = "acrobot"
ROUTES = {  # route -> (env_node parameters, head_node parameters)
    "rgb8": ({"publish": "both", "frame_format": "rgb8"}, {"input": "frames", "image_transport": "raw"}),
    "mono8": ({"publish": "both", "frame_format": "mono8"}, {"input": "frames", "image_transport": "raw"}),
    "png": ({"publish": "both", "frame_format": "mono8", "compressed": "true"},
            {"input": "frames", "image_transport": "compressed"}),
}
HEADS = ("teacher", "d512", "d16", "d8", "angle", "amplitude")
SEED = 21


def set_head(loop: RosLoop, head: str) -> None:
    """``head:=<head>`` on the loop's head_node through its parameter service (the hot swap)."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(loop.node, "head_node")
    assert client.wait_for_services(timeout_sec=30), "head_node's parameter services"
    future = client.set_parameters([Parameter("head", value=head)])
    loop.spin_until(future.done, 60, f"head:={head} to be set")
    result = future.result().results[0]
    assert result.successful, result.reason


def one_episode(loop: RosLoop) -> tuple[range, list[dict]]:
    """Abandon the episode under way (vkd/reset) and trace the next one whole, every answer included."""
    start = loop.restart_episode()
    episodes = range(start, start + 1)
    return episodes, whole_episodes(loop, episodes)


@pytest.mark.parametrize("route", list(ROUTES))
def test_every_step_of_every_head_over_a_frames_route_equals_in_process(route):
    """One env_node + head_node per route; the head is swapped (``head`` param) between episodes, and
    each episode after a swap is compared step by step with in-process evaluation of that head."""
    teacher = paths.default_teacher_path(ENV)
    env_params, head_params = ROUTES[route]
    loop = RosLoop(ENV, "teacher", teacher, None, seed=SEED, episodes=0, attach=StepTrace,
                   env_params={"resend_s": 60.0, **env_params}, head_params=head_params)
    traced = {}
    try:
        for head in HEADS:
            if head != "teacher":
                set_head(loop, head)
            traced[head] = one_episode(loop)
        diag = lambda: loop.diagnostics.get("vkd/head_node", {})  # noqa: E731  (1 Hz: wait for one that counts all)
        loop.spin_until(lambda: diag().get("head") == HEADS[-1] and int(diag().get("actions", 0)) >= sum(
            len(got) for _, got in traced.values()), 10, "head diagnostics counting the last episode")
        head_diag = dict(diag())
    finally:
        loop.close()
    for head, (episodes, got) in traced.items():
        ckpt = None if head == "teacher" else paths.default_head_path(ENV, head)
        policy = load_policy(ckpt or teacher, teacher=teacher if ckpt else None)
        want = trace(policy, ENV, len(episodes), seed=SEED, first=episodes.start,
                     renderer="gymnasium" if route == "rgb8" else "fast")
        assert sorted(action_shares(want, 3))[-2] >= 0.3, head  # two actions, each on >= 30 % of steps: frames decide
        assert {st["head"] for st in got} == {head}, f"{head} over {route}: answered by {({st['head'] for st in got})}"
        # the listener may miss a stacked observation here (the head never reads that topic, and its writer keeps
        # depth 1): such a step is checked on its logits and action only; most are checked on all three
        assert_same_steps(got, want, what=f"{head} over {route} frames", observations_optional=True)
        assert sum(st["obs_sha256"] is not None for st in got) >= len(got) // 2, "the listener saw too few observations"
    # the head stacked frames itself: its stack restarted at each new episode, and no frame was malformed
    assert int(head_diag.get("stack_restarts_episode", 0)) >= len(HEADS), head_diag
    assert head_diag.get("malformed") == "0", head_diag
    assert head_diag.get("swaps") == str(len(HEADS) - 1), head_diag


def test_1000_mixed_malformed_frames_unpaced_change_no_step_of_a_frames_loop():
    """Junk on the frames topics while a frames loop runs (bad encodings, sizes, steps, short data, a
    10^10-pixel PNG header, corrupt bytes; unpaced): the head counts every one by kind, answers none,
    and every step of the episodes around them is still the in-process one."""
    import struct

    import numpy as np
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CompressedImage, Image

    from vkd_env.images import frame_to_compressed
    from vkd_env.topics import COMPRESSED_SUFFIX, IMAGE_TOPIC

    head = "angle"
    teacher, ckpt = paths.default_teacher_path(ENV), paths.default_head_path(ENV, head)
    env_params, head_params = ROUTES["mono8"]
    loop = RosLoop(ENV, head, teacher, ckpt, seed=33, episodes=0, attach=StepTrace,
                   env_params={**env_params, "resend_s": 60.0}, head_params={**head_params, "image_transport": "any"})
    png = bytes(frame_to_compressed(np.zeros((16, 16), np.uint8), "mono8", 0, "").data)
    huge = png[:16] + struct.pack(">II", 100_000, 100_000) + png[24:]
    junk = [Image(encoding="yuv422", height=84, width=84, step=168, data=bytes(84 * 168)),
            Image(encoding="rgb8", height=0, width=0, step=0, data=b""),
            Image(encoding="mono8", height=84, width=84, step=84, data=bytes(100)),
            Image(encoding="rgb8", height=84, width=84, step=100, data=bytes(84 * 252)),
            CompressedImage(format="png", data=huge), CompressedImage(format="png", data=png[:40] + bytes(60))]
    try:
        # transient local: the head's frame reader asks for it (a volatile writer would never match)
        qos = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        raw = loop.node.create_publisher(Image, IMAGE_TOPIC, qos)
        packed = loop.node.create_publisher(CompressedImage, IMAGE_TOPIC + COMPRESSED_SUFFIX, qos)
        loop.spin_until(lambda: raw.get_subscription_count() >= 1 and packed.get_subscription_count() >= 1, 30,
                        "the head to discover the injector")
        loop.spin_until(lambda: loop.attached.count(range(loop.first_episode, 10**6)) >= 5, 60, "the loop running")
        for k in range(1000):
            msg = junk[k % len(junk)]
            msg.header.stamp.sec, msg.header.stamp.nanosec = 1, k  # stamps of no real frame
            (packed if isinstance(msg, CompressedImage) else raw).publish(msg)
        counted = lambda: int(loop.diagnostics.get("vkd/head_node", {}).get("malformed", 0))  # noqa: E731
        loop.spin_until(lambda: counted() >= 1000, 60, "the head to count 1000 malformed frames")
        done = {int(e["episode"]) for e in loop.episodes}
        episodes = range(loop.first_episode, max(done | {loop.first_episode}) + 2)
        loop.spin_until(lambda: {int(e["episode"]) for e in loop.episodes} >= set(episodes), 120, f"episodes {episodes}")
        total = sum(int(e["length"]) for e in loop.episodes if int(e["episode"]) in episodes)
        loop.spin_until(lambda: loop.attached.count(episodes) >= total, 120, "every transition")
        loop.spin_until(lambda: loop.attached.last_answered(episodes), 10, "the last step's answer")
        got = loop.attached.steps(episodes)
        diag = dict(loop.diagnostics["vkd/head_node"])
        junk_answered = [st for st in loop.attached.actions if 1_000_000_000 <= st < 1_000_001_000]
    finally:
        loop.close()
    assert counted_kinds(diag) == {"encoding": 167, "size": 333, "data": 167, "step": 167, "compressed": 166}, diag
    assert junk_answered == []  # no junk frame (stamped 1 s + k ns) got an answer
    want = trace(load_policy(ckpt, teacher=teacher), ENV, len(episodes), seed=33, first=episodes.start)
    assert_same_steps(got, want, what="frames loop under junk", observations_optional=True)


def counted_kinds(diag: dict) -> dict[str, int]:
    return {k[len("malformed_"):]: int(v) for k, v in diag.items() if k.startswith("malformed_") and int(v)}
