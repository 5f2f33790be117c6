"""Evaluation protocol: greedy episodes in the pixel env, episode i seeded with ``seed + i``.

Episodes run in parallel slots of a :class:`vkd_env.vector.PixelBatch` (a builtin env) or
:class:`vkd_env.vector.GymBatch` (any other gymnasium id) with batched inference;
each episode's dynamics depend only on its seed and the policy, so the numbers are the same for a
seed whatever the slot count, and equal to stepping :class:`vkd_env.PixelEnv` one by one.
"""
from __future__ import annotations

import argparse
import json
import time
from typing import Callable

import numpy as np

from vkd_env.vector import make_batch

ActFn = Callable[[np.ndarray], np.ndarray]


def evaluate(act: ActFn, env: str, episodes: int = 100, seed: int = 0, n_envs: int = 16,
             progress: bool = False, desc: str = "evaluate") -> dict:
    """Run ``episodes`` greedy episodes; returns mean, std and every episode's return and length."""
    if episodes < 1:
        raise ValueError("episodes must be >= 1")
    batch = make_batch(env, min(n_envs, episodes))
    returns = np.zeros(episodes)
    lengths = np.zeros(episodes, dtype=np.int64)
    slot_episode = list(range(batch.n))
    batch.reset(range(batch.n), [seed + e for e in slot_episode])
    next_episode = batch.n
    active = list(range(batch.n))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc=desc, unit="ep", leave=False)
    start = time.perf_counter()
    steps = 0
    while active:
        actions = act(batch.obs[active])
        _, reward, term, trunc = batch.step(active, actions)
        steps += len(active)
        still = []
        for k, slot in enumerate(active):
            e = slot_episode[slot]
            returns[e] += reward[k]
            lengths[e] += 1
            if term[k] or trunc[k]:
                if bar is not None:
                    bar.update(1)
                if next_episode < episodes:
                    slot_episode[slot] = next_episode
                    batch.reset([slot], [seed + next_episode])
                    next_episode += 1
                    still.append(slot)
            else:
                still.append(slot)
        active = still
    if bar is not None:
        bar.close()
    if hasattr(batch, "close"):
        batch.close()
    wall = time.perf_counter() - start
    return {"env": env, "episodes": episodes, "seed": seed, "mean": float(returns.mean()), "std": float(returns.std()),
            "returns": returns.tolist(), "lengths": lengths.tolist(), "steps": int(steps), "wall_s": wall,
            "steps_per_s": steps / max(wall, 1e-9)}


def observation_sha256(obs: np.ndarray) -> str:
    """The hash of one [4, 84, 84] uint8 observation, as :func:`trace` and a ROS listener compute it."""
    import hashlib

    return hashlib.sha256(np.ascontiguousarray(obs, dtype=np.uint8).tobytes()).hexdigest()


def trace(policy, env: str, episodes: int, seed: int = 0, first: int = 0, renderer: str = "fast") -> list[dict]:
    """Every step of greedy episodes ``first .. first + episodes - 1``, one env stepped one by one as
    ``env_node`` steps it (episode k seeded ``seed + k``): episode, t, observation hash, logits, action
    and reward. ``renderer="gymnasium"`` draws with gymnasium's own renderer (as env_node does when it
    publishes full-size frames).

    The per-step reference that every other route (ROS, a bag replay) is compared with.
    """
    from vkd_env.envs import GymPixelEnv, PixelEnv, _builtin

    name = _builtin(env)
    pixel_env = PixelEnv(name, renderer=renderer) if name is not None else GymPixelEnv(env)
    limit = pixel_env.step_limit  # a builtin's MAX_STEPS; a gymnasium id's own limit, else NO_LIMIT_STEPS
    steps = []
    for episode in range(first, first + episodes):
        obs, _ = pixel_env.reset(seed=seed + episode)
        done, t = False, 0
        while not done:
            logits = policy.logits(obs[None])[0]
            action = int(np.argmax(logits))
            steps.append({"episode": episode, "t": t, "obs_sha256": observation_sha256(obs),
                          "logits": [float(x) for x in logits], "action": action})
            obs, reward, terminated, truncated, _ = pixel_env.step(action)
            steps[-1]["reward"] = float(reward)
            done, t = terminated or truncated or t + 1 >= limit, t + 1
    pixel_env.close()
    return steps


def check_env_id(policy, env_id: str, path, env: str) -> None:
    """Refuse a checkpoint trained for another task than ``--env``, naming both."""
    from vkd_env.errors import VkdError

    if policy.metadata["env_id"] != env_id:
        raise VkdError(f"{path} was trained on {policy.metadata['env_id']}, not {env_id} (--env {env})",
                       f"pass --env {policy.metadata['env_id']}, or a checkpoint for {env}")


def policy_act(policy) -> ActFn:
    return lambda obs: policy.act(obs)


def run(args: argparse.Namespace) -> int:
    """``vkd evaluate``."""
    from vkd_env.envs import spec
    from vkd_policy import load_policy

    from vkd_policy.readout import check_readout, configure_readout

    task = spec(args.env)  # an unknown id, no rgb_array render, continuous actions: refused here
    shots, noise, device_model = (getattr(args, k, d) for k, d in (("shots", 0), ("noise", ""), ("device_model", "")))
    check_readout(shots, noise, device_model)  # a bad read-out: refused before the checkpoint is even read
    import torch

    torch.set_num_threads(getattr(args, "threads", 1))
    policy = load_policy(args.policy, expect_actions=task.n_actions)
    check_env_id(policy, task.id, args.policy, args.env)
    # as head_node answers with the same parameters: the shots drawn from a generator seeded --seed
    readout = configure_readout(policy.head, shots, noise, device_model, args.seed)
    result = evaluate(policy_act(policy), args.env, args.episodes, args.seed, progress=not args.json)
    result["policy"] = str(args.policy)
    result["readout"] = readout
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{args.policy} on {task.id}: {result['mean']:.1f} ± {result['std']:.1f} over "
              f"{args.episodes} episodes (seeds {args.seed}..{args.seed + args.episodes - 1}), "
              f"{result['steps_per_s']:.0f} env steps/s; read-out: {readout}")
    return 0
