"""Same actions on every route: env_node + head_node over ROS with camera-like frames give, step by
step, what in-process evaluation gives on the env's own stacked observations.

env_node publishes ``both`` (its stacked observation, which this listener hashes, and the frame with
the same stamp); head_node reads only the frames (``input:=frames``) and stacks them with the
checkpoint's contract. Each of the six shipped policies (the teacher and the five distilled heads
users deploy; bang-bang Acrobot policies whose action flips with the frames) drives two whole
episodes on one frames route, each route (full-size rgb8, mono8 84x84, PNG-compressed) with two heads. ``tests/test_head_frames.py`` puts every route through one head frame by frame.
"""
from __future__ import annotations

import pytest

from steptrace import StepTrace, action_shares, assert_same_steps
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
CASES = [("teacher", "rgb8"), ("d512", "mono8"), ("d16", "png"), ("d8", "rgb8"), ("angle", "mono8"), ("amplitude", "png")]


@pytest.mark.parametrize("head,route", CASES, ids=[f"{h}-{r}" for h, r in CASES])
def test_every_step_over_a_frames_route_equals_in_process(head, route):
    teacher = paths.default_teacher_path(ENV)
    ckpt = None if head == "teacher" else paths.default_head_path(ENV, head)
    env_params, head_params = ROUTES[route]
    loop = RosLoop(ENV, head, teacher, ckpt, seed=21, episodes=0, attach=StepTrace,
                   env_params={**env_params, "resend_s": 60.0}, head_params=head_params)
    episodes = range(loop.first_episode, loop.first_episode + 2)
    try:
        loop.spin_until(lambda: {int(e["episode"]) for e in loop.episodes} >= set(episodes), 300, f"episodes {episodes}")
        lengths = {int(e["episode"]): int(e["length"]) for e in loop.episodes}
        total = sum(lengths[k] for k in episodes)
        loop.spin_until(lambda: len(loop.attached.steps(episodes)) >= total, 30, "every transition")
        # a step's answer and its transition travel on two topics: the last answers may still be on the way
        # (one writer, in order: once the last step's answer is here, every earlier one is)
        loop.spin_until(lambda: loop.attached.steps(episodes)[-1]["action"] is not None, 10, "the last step's answer")
        got = loop.attached.steps(episodes)
        answered = lambda: int(loop.diagnostics.get("vkd/head_node", {}).get("actions", 0))  # noqa: E731
        loop.spin_until(lambda: answered() >= total, 10, "head diagnostics counting every answer")  # 1 Hz
        head_diag = dict(loop.diagnostics["vkd/head_node"])
    finally:
        loop.close()
    policy = load_policy(ckpt or teacher, teacher=teacher if ckpt else None)
    want = trace(policy, ENV, len(episodes), seed=21, first=episodes.start,
                 renderer="gymnasium" if route == "rgb8" else "fast")
    assert sorted(action_shares(want, 3))[-2] >= 0.3  # two actions, each on >= 30 % of steps: frames decide
    # the listener may miss a stacked observation here (the head never reads that topic, and its writer keeps
    # depth 1): such a step is checked on its logits and action only; most are checked on all three
    assert_same_steps(got, want, what=f"{head} over {route} frames", observations_optional=True)
    assert sum(s["obs_sha256"] is not None for s in got) >= len(got) // 2, "the listener saw too few observations"
    # the head stacked frames itself: it restarted its stack at each episode, never answered a resend
    assert int(head_diag.get("stack_restarts_episode", 0)) >= 1, head_diag
    assert head_diag.get("malformed") == "0", head_diag
