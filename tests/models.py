"""Checkpoints with fixed random weights, laid out like a vkd checkout's models/ (for VKD_HOME)."""
from __future__ import annotations

from pathlib import Path

import torch

from vkd_policy.encoder import random_encoder, state_sha256
from vkd_policy.heads import TeacherHead, make_head
from vkd_policy.policy import save_head, save_teacher

ENV_IDS = {"cartpole": "vkd/CartPolePixels-v0", "acrobot": "vkd/AcrobotPixels-v0"}


def make_models(home: Path, env: str = "cartpole", heads=("d8", "amplitude"), seed: int = 0) -> Path:
    n_actions = 2 if env == "cartpole" else 3
    torch.manual_seed(seed)
    encoder = random_encoder(seed, preprocess="invert")
    teacher_path = home / "models" / "teachers" / f"{env}_seed0.pt"
    save_teacher(teacher_path, encoder, TeacherHead(n_actions), ENV_IDS[env], {"test": True})
    for name in heads:
        head = make_head(name, n_actions)
        save_head(home / "models" / "heads" / f"{env}_seed0_{name}.pt", name, head, n_actions, ENV_IDS[env],
                  state_sha256(encoder.state_dict()), f"models/teachers/{env}_seed0.pt", {"test": True})
    return home
