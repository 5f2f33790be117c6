"""The test models themselves: their action depends on the frame, or no equivalence test could fail."""
from __future__ import annotations

import numpy as np
import pytest

from models import N_ACTIONS, make_models
from vkd_policy import load_policy
from vkd_train.learn.evaluation import evaluate

HEADS = ("d512", "d16", "d8", "angle", "amplitude")


@pytest.mark.slow
@pytest.mark.parametrize("env", ["cartpole", "acrobot"])
def test_every_test_model_picks_every_action_on_a_real_share_of_its_own_frames(tmp_path, env):
    home = make_models(tmp_path, env=env, heads=HEADS)
    teacher_path = home / f"models/teachers/{env}_seed0.pt"
    teacher = load_policy(teacher_path)
    for name in ("teacher", *HEADS):
        policy = teacher if name == "teacher" else load_policy(home / f"models/heads/{env}_seed0_{name}.pt",
                                                               teacher=teacher_path)
        actions, agree = [], []

        def act(obs):
            a = policy.act(obs)
            actions.extend(a.tolist())
            agree.extend((teacher.act(obs) == a).tolist())
            return a

        evaluate(act, env, episodes=2, seed=3)
        shares = np.bincount(actions, minlength=N_ACTIONS[env]) / len(actions)
        assert shares.min() >= 0.1, (name, shares)  # every action on at least a tenth of the frames
        assert np.mean(agree) >= 0.75, (name, np.mean(agree))  # and close to its teacher
