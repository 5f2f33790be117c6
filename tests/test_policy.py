"""Frozen encoder, checkpoints and composition: load_policy refuses what does not fit, by name."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from models import make_models
from vkd_env.errors import VkdError
from vkd_policy import load_policy
from vkd_policy.encoder import NatureCNN, random_encoder, state_sha256
from vkd_policy.heads import make_head
from vkd_policy.policy import save_head


def test_encoder_is_naturecnn_compatible_and_frozen():
    from stable_baselines3.common.torch_layers import NatureCNN as SB3NatureCNN
    import gymnasium as gym

    sb3 = SB3NatureCNN(gym.spaces.Box(0, 255, (4, 84, 84), np.uint8), 512)
    ours = NatureCNN()
    ours.load_state_dict(sb3.state_dict())  # same keys and shapes
    obs = torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8)
    torch.testing.assert_close(ours(obs), sb3(obs.float() / 255.0))
    enc = random_encoder(0)
    assert not enc.training and not any(p.requires_grad for p in enc.parameters())
    assert enc(obs).shape == (3, 512)


def test_load_policy_composes_teacher_and_heads(tmp_path):
    home = make_models(tmp_path)
    teacher = load_policy(home / "models/teachers/cartpole_seed0.pt")
    obs = np.random.default_rng(0).integers(0, 256, (5, 4, 84, 84), dtype=np.uint8)
    assert teacher.logits(obs).shape == (5, 2) and teacher.act(obs).shape == (5,)
    assert teacher.act(obs[0]).shape == (1,)
    d8 = load_policy(home / "models/heads/cartpole_seed0_d8.pt", teacher=home / "models/teachers/cartpole_seed0.pt")
    torch.testing.assert_close(d8.features(obs), teacher.features(obs))  # same frozen encoder
    assert d8.logits(obs).shape == (5, 2)


def test_mismatches_are_refused_with_the_reason(tmp_path):
    home = make_models(tmp_path)
    other = make_models(tmp_path / "other", seed=1)
    head = home / "models/heads/cartpole_seed0_d8.pt"
    with pytest.raises(VkdError, match="encoder mismatch"):
        load_policy(head, teacher=other / "models/teachers/cartpole_seed0.pt")
    with pytest.raises(VkdError, match="holds a 'd8' head, not 'angle'"):
        load_policy(head, teacher=home / "models/teachers/cartpole_seed0.pt", expect_head="angle")
    with pytest.raises(VkdError, match="has 2 actions, the environment has 3"):
        load_policy(head, teacher=home / "models/teachers/cartpole_seed0.pt", expect_actions=3)
    cartpole_teacher = load_policy(home / "models/teachers/cartpole_seed0.pt")
    acro = tmp_path / "acrobot_d8.pt"  # a head on this encoder, for another env
    save_head(acro, "d8", make_head("d8", 3), 3, "vkd/AcrobotPixels-v0",
              state_sha256(cartpole_teacher.encoder.state_dict()), "models/teachers/cartpole_seed0.pt", {})
    with pytest.raises(VkdError, match="does not fit teacher"):
        load_policy(acro, teacher=home / "models/teachers/cartpole_seed0.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(VkdError, match="not a readable torch checkpoint"):
        load_policy(bad)
    with pytest.raises(VkdError, match="does not exist"):
        load_policy(tmp_path / "missing.pt")


def test_checkpoint_weights_that_do_not_fit_the_metadata_are_refused(tmp_path):
    home = make_models(tmp_path)
    teacher = load_policy(home / "models/teachers/cartpole_seed0.pt")
    from vkd_policy.encoder import state_sha256

    wrong = tmp_path / "wrong.pt"
    save_head(wrong, "d16", make_head("d8", 2), 2, "vkd/CartPolePixels-v0",
              state_sha256(teacher.encoder.state_dict()), "models/teachers/cartpole_seed0.pt", {})
    with pytest.raises(VkdError, match="do not fit a 'd16' head"):
        load_policy(wrong, teacher=home / "models/teachers/cartpole_seed0.pt")
