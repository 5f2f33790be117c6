"""A task vkd does not ship, for tests: reach the target on a line, seen only through its renders.

``gymnasium.make("toyenv:ToyReach-v0")`` (the ``module:`` prefix imports this module, which registers the
id, in any process that has ``tests/`` on its path). State ``[position, target]`` in [-1, 1]; actions
0 (left) and 1 (right) move by 0.1; the episode ends when the position is within 0.1 of the target
(reward +1) and is cut after 40 steps; every other step costs 0.05. The ``rgb_array`` render (64x64) draws
the position as a black block and the target as a grey bar, so a pixel policy must look at both."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class ToyReach(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, render_mode: str | None = None):
        self.render_mode = render_mode
        self.observation_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)
        self.pos = self.target = 0.0

    def _obs(self) -> np.ndarray:
        return np.array([self.pos, self.target], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos, self.target = (float(x) for x in self.np_random.uniform(-0.9, 0.9, size=2))
        while abs(self.pos - self.target) < 0.3:
            self.target = float(self.np_random.uniform(-0.9, 0.9))
        return self._obs(), {}

    def step(self, action):
        self.pos = float(np.clip(self.pos + (0.1 if int(action) == 1 else -0.1), -1.0, 1.0))
        reached = abs(self.pos - self.target) < 0.1
        return self._obs(), (1.0 if reached else -0.05), reached, False, {}

    def render(self):
        frame = np.full((64, 64, 3), 255, dtype=np.uint8)

        def col(x):
            return int(round((x + 1) / 2 * 59))

        frame[8:56, col(self.target):col(self.target) + 4] = 150
        frame[24:40, col(self.pos):col(self.pos) + 5] = 0
        return frame


if "ToyReach-v0" not in gym.registry:
    gym.register(id="ToyReach-v0", entry_point="toyenv:ToyReach", max_episode_steps=40, reward_threshold=0.5)


class ToyNoRender(ToyReach):
    """The same task without an ``rgb_array`` render: vkd must refuse it by name."""

    metadata = {"render_modes": []}

    def render(self):
        return None


if "ToyNoRender-v0" not in gym.registry:
    gym.register(id="ToyNoRender-v0", entry_point="toyenv:ToyNoRender", max_episode_steps=40)
