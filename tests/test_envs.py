"""Pixel environments: the fast renderer against gymnasium's reference, and the env API against v1."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import vkd_env
from vkd_env.render import FastRenderer, ReferenceRenderer

V1 = {"cartpole": "CartPole-v1", "acrobot": "Acrobot-v1"}


def trajectory_states(env: str, n: int, seed: int = 0) -> np.ndarray:
    """States visited by real v1 trajectories: a noisy balancing controller (CartPole, so the
    episodes are long and cover the track) or random torques (Acrobot, which swings widely)."""
    base = gym.make(V1[env]).unwrapped
    rng = np.random.default_rng(seed)
    base.reset(seed=seed)
    out, t, episode = [], 0, 0
    while len(out) < n:
        s = np.array(base.state, dtype=np.float64)
        out.append(s)
        if env == "cartpole":
            push = s[2] * 10 + s[3] * 2 + s[1] * 0.5 + rng.normal(0, 0.5) > 0
            action = int(push) if rng.random() > 0.2 else int(rng.integers(2))
        else:
            action = int(rng.integers(3))
        _, _, terminated, _, _ = base.step(action)
        t += 1
        if terminated or t >= 500:
            episode, t = episode + 1, 0
            base.reset(seed=seed + episode)
    return np.array(out)


@pytest.mark.slow
@pytest.mark.parametrize("env", ["cartpole", "acrobot"])
def test_fast_renderer_is_faithful_to_gymnasium_on_2000_trajectory_states(env):
    states = trajectory_states(env, 2000)
    reference = ReferenceRenderer(env).frames(states).astype(int)
    for kernels in ("auto", "numpy"):
        fast = FastRenderer(env, kernels=kernels)
        frames = fast.frames(states[:2000 if kernels == "auto" else 200]).astype(int)
        diff = np.abs(frames - reference[: len(frames)])
        assert diff.mean() <= 0.002, (kernels, diff.mean())  # docs/environments.md: 0.0008 and 0.0010
        assert (diff > 8).mean() <= 1e-4, (kernels, (diff > 8).mean())
    # single-frame and batched calls agree
    assert np.array_equal(fast.frame(states[7]), fast.frames(states[7:8])[0])


def test_the_renderer_sees_the_state():
    """A fidelity test could pass on blank frames; this one cannot."""
    fast = FastRenderer("cartpole")
    left, right = fast.frame([-1.0, 0, 0, 0]), fast.frame([1.0, 0, 0, 0])
    assert np.abs(left.astype(int) - right).sum() > 1000
    assert left.min() < 50  # the black cart is there


@pytest.mark.parametrize("env", ["cartpole", "acrobot"])
def test_env_api_matches_v1(env):
    pixel = vkd_env.make(env)
    check_env(pixel.unwrapped, skip_render_check=True)
    assert pixel.spec.max_episode_steps == 500
    assert pixel.spec.reward_threshold == {"cartpole": 475.0, "acrobot": -100.0}[env]
    ref = gym.make(V1[env])
    for seed in (0, 1, 123):
        obs, info = pixel.reset(seed=seed)
        ref_obs, _ = ref.reset(seed=seed)
        assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
        np.testing.assert_array_equal(info["state"], ref_obs)
        # padding after reset: the reset frame repeated
        assert all(np.array_equal(obs[0], obs[k]) for k in range(1, 4))
        rng = np.random.default_rng(seed)
        total, ref_total = 0.0, 0.0
        for t in range(600):
            a = int(rng.integers(pixel.action_space.n))
            obs2, r, term, trunc, info = pixel.step(a)
            ref_obs, ref_r, ref_term, ref_trunc, _ = ref.step(a)
            np.testing.assert_array_equal(info["state"], ref_obs)
            assert (r, term, trunc) == (ref_r, ref_term, ref_trunc)
            total += r
            ref_total += ref_r
            assert np.array_equal(obs2[:3], obs[1:])  # oldest first: the stack shifts by one
            obs = obs2
            if term or trunc:
                break
        assert total == ref_total


def test_gymnasium_reference_path_is_selectable():
    env = vkd_env.make("cartpole", renderer="gymnasium")
    obs, _ = env.reset(seed=0)
    fast_obs, _ = vkd_env.make("cartpole").reset(seed=0)
    assert np.abs(obs.astype(int) - fast_obs).max() <= 1
