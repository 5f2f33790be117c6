"""The whole loop over ROS 2: env_node + head_node apply, step by step, what in-process evaluation does.

Compared per step: the observation the env published (its hash), the logits and the action that
answered it, the reward. The policies are frame-dependent test models (``tests/models.py``), so a
stale, transposed or dropped frame changes actions and logits and fails the test.
"""
from __future__ import annotations

import pytest

from models import N_ACTIONS, make_models
from steptrace import action_shares, assert_same_steps, ros_trace
from vkd_policy import load_policy
from vkd_train.learn.evaluation import trace


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("env,head", [("cartpole", "d8"), ("acrobot", "angle"), ("acrobot", "teacher"),
                                      ("acrobot", "amplitude")])
def test_every_step_over_ros_equals_in_process(tmp_path, env, head):
    home = make_models(tmp_path, env=env, heads=() if head == "teacher" else (head,))
    teacher = home / f"models/teachers/{env}_seed0.pt"
    ckpt = None if head == "teacher" else home / f"models/heads/{env}_seed0_{head}.pt"
    episodes, got, results, _ = ros_trace(env, head, teacher, ckpt, 2 if env == "cartpole" else 3, seed=11)
    policy = load_policy(ckpt or teacher, teacher=teacher if ckpt else None)
    want = trace(policy, env, len(episodes), seed=11, first=episodes.start)
    assert min(action_shares(want, N_ACTIONS[env])) >= 0.1  # the comparison can see a wrong frame
    assert_same_steps(got, want)
    returns = {int(e["episode"]): float(e["return"]) for e in results}
    assert [returns[k] for k in episodes] == [sum(s["reward"] for s in want if s["episode"] == k) for k in episodes]
