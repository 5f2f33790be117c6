"""The pixel environments ``vkd/CartPolePixels-v0`` and ``vkd/AcrobotPixels-v0``.

Dynamics, rewards, termination and seeding are gymnasium's ``CartPole-v1`` /
``Acrobot-v1`` themselves (the env wraps the unwrapped v1 class and delegates
``step``/``reset``), so ``reset(seed=s)`` starts from the same state as the v1 env.
The registered ids add the v1 500-step time limit and reward thresholds (475, -100).

Observation: uint8 [4, 84, 84], the 4 most recent grayscale frames, oldest first.
**Padding after reset:** the reset frame is repeated 4 times (like gymnasium's
``FrameStackObservation(padding_type="reset")``). Training, recording and deployment all
use this class (or the contract's :class:`~vkd_env.contract.FrameStack` for frames that arrive one
by one), so the padding is identical everywhere: the observation contract
(:mod:`vkd_env.contract`) is the one implementation of frame -> observation.

``info["state"]`` carries the underlying v1 state vector (float32), e.g. for state teachers.
"""
from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vkd_env.contract import DEFAULT, FrameStack
from vkd_env.render import BASE_IDS, FRAME, make_renderer, to_frame

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame (reference renderer) needs no screen
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

STACK = DEFAULT.stack
ENV_IDS = {"cartpole": "vkd/CartPolePixels-v0", "acrobot": "vkd/AcrobotPixels-v0"}
THRESHOLDS = {"cartpole": 475.0, "acrobot": -100.0}
MAX_STEPS = 500


def base_class(env: str):
    from gymnasium.envs.classic_control import AcrobotEnv, CartPoleEnv

    return {"cartpole": CartPoleEnv, "acrobot": AcrobotEnv}[env]


class PixelEnv(gym.Env):
    """CartPole-v1 or Acrobot-v1 seen through 4 stacked 84x84 grayscale frames."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, env: str = "cartpole", renderer: str = "fast", render_mode: str | None = None):
        if env not in BASE_IDS:
            raise ValueError(f"env must be one of {', '.join(BASE_IDS)}, got {env!r}")
        self.env_name = env
        self.renderer_name = renderer
        self.render_mode = render_mode
        needs_pygame = renderer == "gymnasium" or render_mode == "rgb_array"
        self.base = base_class(env)(render_mode="rgb_array" if needs_pygame else None)
        self._fast = make_renderer(env, "fast") if renderer == "fast" else None
        if renderer not in ("fast", "gymnasium"):
            raise ValueError(f"renderer must be 'fast' or 'gymnasium', got {renderer!r}")
        self.action_space = self.base.action_space
        self.observation_space = spaces.Box(0, 255, (STACK, FRAME, FRAME), dtype=np.uint8)
        self.state_space = self.base.observation_space
        self.contract = DEFAULT
        self.stack = FrameStack(self.contract)
        self.last_rgb: np.ndarray | None = None  # gymnasium renderer: the RGB render behind the newest frame

    def _frame(self) -> np.ndarray:
        if self._fast is not None:
            return self._fast.frame(np.asarray(self.base.state, dtype=np.float64))
        self.last_rgb = self.base.render()  # kept: render() returns it instead of drawing the same state twice
        return to_frame(self.last_rgb)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        state, info = self.base.reset(seed=seed, options=options)
        obs = self.stack.reset(self._frame())
        return obs, {**info, "state": np.asarray(state, dtype=np.float32)}

    def step(self, action):
        state, reward, terminated, truncated, info = self.base.step(action)
        obs = self.stack.push(self._frame())
        return obs, float(reward), bool(terminated), bool(truncated), {**info, "state": np.asarray(state, dtype=np.float32)}

    def render(self):
        """The full-resolution RGB frame of gymnasium's own renderer (uint8 [H, W, 3]: 400x600 CartPole,
        500x500 Acrobot). With ``renderer="gymnasium"`` it is the very render the newest observation frame
        was made from (kept by the last ``reset``/``step``, not drawn again)."""
        if self.render_mode != "rgb_array":
            return None
        return self.last_rgb if self.last_rgb is not None else self.base.render()

    def close(self) -> None:
        self.base.close()


def register() -> None:
    """Register the vkd ids with gymnasium (idempotent; done on ``import vkd_env``)."""
    for env, env_id in ENV_IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="vkd_env.envs:PixelEnv",
            kwargs={"env": env},
            max_episode_steps=MAX_STEPS,
            reward_threshold=THRESHOLDS[env],
        )


def make(env: str, renderer: str = "fast", **kwargs) -> gym.Env:
    """``gymnasium.make`` of the vkd id for ``env`` (cartpole|acrobot)."""
    register()
    if env not in ENV_IDS:
        from vkd_env.errors import VkdError

        raise VkdError(f"unknown env {env!r}", f"use one of: {', '.join(ENV_IDS)}")
    return gym.make(ENV_IDS[env], renderer=renderer, **kwargs)
