"""``vkd agreement --bag PATH --policy PATH``: how closely a student follows the recorded teacher.

The student (frozen encoder + head, or a teacher) runs on the bag's recorded observations; the
report is the action agreement (argmax equal to the recorded teacher action) and the mean
KL(softmax(z^T) || softmax(z^S)) at temperature 1, over every recorded step.
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from vkd_env.errors import VkdError


def agreement(bag, policy, batch: int = 256) -> dict:
    from vkd_train.bags.dataset import read_bag, read_observations

    stamps, frames = read_observations(bag)
    arrays = read_bag(bag)
    if not np.array_equal(stamps, arrays.stamps):
        raise VkdError(f"{bag}: observations and teacher outputs are not aligned", "re-record the bag")
    if policy.n_actions != arrays.logits.shape[1]:
        raise VkdError(f"the policy has {policy.n_actions} actions, the bag {arrays.logits.shape[1]}",
                       "use a policy for the bag's environment")
    logits = np.concatenate([policy.logits(frames[i:i + batch]) for i in range(0, len(frames), batch)])
    t = torch.log_softmax(torch.as_tensor(arrays.logits), 1)
    s = torch.log_softmax(torch.as_tensor(logits), 1)
    kl = (t.exp() * (t - s)).sum(1)
    return {"steps": int(len(frames)), "agreement": float((logits.argmax(1) == arrays.actions).mean()),
            "mean_kl": float(kl.mean())}


def run(args: argparse.Namespace) -> int:
    from vkd_policy import load_policy

    policy = load_policy(args.policy, teacher=args.teacher)
    result = {"bag": args.bag, "policy": args.policy, **agreement(args.bag, policy)}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{args.policy} on {args.bag}: action agreement {result['agreement']:.4f}, mean KL {result['mean_kl']:.5f} "
              f"over {result['steps']} steps")
    return 0
