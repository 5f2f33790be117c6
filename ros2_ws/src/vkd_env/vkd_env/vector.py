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


class GymBatch:
    """K copies of a generic pixel env (:class:`vkd_env.envs.GymPixelEnv` over any gymnasium id) with
    :class:`PixelBatch`'s interface: explicit seeded resets, ``obs`` [K, 4, 84, 84], ``states``. Each slot
    renders through the wrapped env's own ``render()`` (the contract's frame), one after another; the
    time limit is the wrapped env's (``truncated``), and an id without one is cut after
    :data:`vkd_env.envs.NO_LIMIT_STEPS` steps (so an evaluation always ends)."""

    def __init__(self, env: str, n: int, **env_kwargs):
        from vkd_env.envs import GymPixelEnv

        self.env = env
        self.n = n
        self.envs = [GymPixelEnv(env, env_kwargs=env_kwargs or None) for _ in range(n)]
        self.obs = np.zeros((n, STACK, FRAME, FRAME), dtype=np.uint8)
        self.t = np.zeros(n, dtype=np.int64)
        self.n_actions = self.envs[0].n_actions
        self._state: list = [None] * n
        self.limit = self.envs[0].step_limit

    def states(self, idx) -> np.ndarray:
        """The wrapped envs' last observations (a flat Box state), as float64 rows."""
        if self.envs[0].state_space is None:
            raise ValueError(f"{self.env} has no flat vector state")
        return np.array([np.asarray(self._state[i], dtype=np.float64) for i in idx])

    def reset(self, slots, seeds) -> np.ndarray | None:
        slots = list(slots)
        for i, s in zip(slots, seeds):
            self.obs[i], info = self.envs[i].reset(seed=int(s))
            self._state[i] = info.get("state")
            self.t[i] = 0
        return None if self._state[slots[0]] is None else np.array([self._state[i] for i in slots], np.float32)

    def step(self, slots, actions):
        slots = list(slots)
        reward = np.zeros(len(slots))
        term = np.zeros(len(slots), dtype=bool)
        trunc = np.zeros(len(slots), dtype=bool)
        for k, (i, a) in enumerate(zip(slots, actions)):
            self.obs[i], reward[k], term[k], trunc[k], info = self.envs[i].step(int(a))
            self._state[i] = info.get("state")
            self.t[i] += 1
            trunc[k] |= self.t[i] >= self.limit
        state = None if self._state[slots[0]] is None else np.array([self._state[i] for i in slots], np.float32)
        return state, reward, term, trunc

    def close(self) -> None:
        for e in self.envs:
            e.close()


def make_batch(env: str, n: int):
    """A :class:`PixelBatch` of a builtin env (its fast renderer, batched), else a :class:`GymBatch`."""
    from vkd_env.envs import _builtin

    name = _builtin(env)
    return PixelBatch(name, n) if name is not None else GymBatch(env, n)
