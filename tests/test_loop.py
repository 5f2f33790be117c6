"""The whole loop over ROS 2: env_node + head_node give the same returns as in-process evaluation."""
from __future__ import annotations

import pytest

from models import make_models
from vkd_policy import load_policy
from vkd_train.learn.evaluation import evaluate
from vkd_train.launch.ros_eval import evaluate_over_ros


@pytest.mark.slow
@pytest.mark.parametrize("env,head", [("cartpole", "d8"), ("acrobot", "angle")])
def test_evaluation_over_ros_equals_in_process(tmp_path, env, head):
    home = make_models(tmp_path, env=env, heads=(head,))
    teacher = home / f"models/teachers/{env}_seed0.pt"
    ckpt = home / f"models/heads/{env}_seed0_{head}.pt"
    over_ros = evaluate_over_ros(env, head, teacher, ckpt, episodes=3, seed=11, timeout=300)
    policy = load_policy(ckpt, teacher=teacher)
    local = evaluate(policy.act, env, episodes=3, seed=11)
    assert over_ros["returns"] == local["returns"]
