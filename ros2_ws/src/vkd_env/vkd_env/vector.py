"""Many pixel envs stepped together, their frames rendered in one batched call.

:class:`PixelBatch` keeps K copies of the v1 env with their frame stacks (same padding rule as
:class:`vkd_env.envs.PixelEnv`). Slots are reset explicitly with a seed (no auto-reset), which is
what a deterministic evaluation over seeded episodes needs. Same dynamics and frames as K
:class:`PixelEnv` instances, much faster (one render call per step for all slots).
"""
from __future__ import annotations

import numpy as np

from vkd_env.envs import MAX_STEPS, STACK, base_class
from vkd_env.render import FRAME, FastRenderer


class PixelBatch:
    def __init__(self, env: str, n: int):
        self.env = env
        self.n = n
        self.bases = [base_class(env)() for _ in range(n)]
        self.renderer = FastRenderer(env)
        self.obs = np.zeros((n, STACK, FRAME, FRAME), dtype=np.uint8)
        self.t = np.zeros(n, dtype=np.int64)
        self.n_actions = int(self.bases[0].action_space.n)

    def states(self, idx) -> np.ndarray:
        return np.array([np.asarray(self.bases[i].state, dtype=np.float64) for i in idx])

    def reset(self, slots, seeds) -> np.ndarray:
        """Reset the given slots with the given seeds; returns their v1 observations."""
        slots = list(slots)
        obs = [self.bases[i].reset(seed=int(s))[0] for i, s in zip(slots, seeds)]
        frames = self.renderer.frames(self.states(slots))
        for k, i in enumerate(slots):
            self.obs[i] = frames[k]
            self.t[i] = 0
        return np.array(obs, dtype=np.float32)

    def step(self, slots, actions):
        """Step the given slots; returns (state obs, rewards, terminated, truncated) for them."""
        slots = list(slots)
        out = [self.bases[i].step(int(a)) for i, a in zip(slots, actions)]
        frames = self.renderer.frames(self.states(slots))
        for k, i in enumerate(slots):
            self.obs[i, :-1] = self.obs[i, 1:]
            self.obs[i, -1] = frames[k]
            self.t[i] += 1
        state = np.array([o[0] for o in out], dtype=np.float32)
        reward = np.array([o[1] for o in out], dtype=np.float64)
        term = np.array([o[2] for o in out], dtype=bool)
        trunc = np.array([o[3] for o in out], dtype=bool) | (self.t[slots] >= MAX_STEPS)
        return state, reward, term, trunc
