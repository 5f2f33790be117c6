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

**Any gymnasium pixel env** (:class:`GymPixelEnv`, id ``vkd/Pixels-v0``): a registered gymnasium id whose
env renders ``rgb_array`` and has a ``Discrete`` action space, seen through the same contract
(``gymnasium.make("vkd/Pixels-v0", env_id="LunarLander-v3")``, or ``make("LunarLander-v3")`` here). Its
frames are the wrapped env's own ``render()``; dynamics, rewards, seeding, termination and the time limit
(the wrapped id's ``max_episode_steps``) are the wrapped env's. :func:`spec` / :func:`n_actions` say what a
task is (id, number of actions, reward threshold) for a vkd name or any such id.
"""
from __future__ import annotations

import os
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vkd_env.contract import DEFAULT, FrameStack
from vkd_env.errors import VkdError
from vkd_env.render import BASE_IDS, FRAME, make_renderer, to_frame

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame (reference renderer) needs no screen
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

STACK = DEFAULT.stack
ENV_IDS = {"cartpole": "vkd/CartPolePixels-v0", "acrobot": "vkd/AcrobotPixels-v0"}
THRESHOLDS = {"cartpole": 475.0, "acrobot": -100.0}
BUILTINS = tuple(ENV_IDS)  # the builtin tasks' vkd names (fast renderers, shipped models), in the paper's order
_LABELS = {"cartpole": "CartPole Pixels", "acrobot": "Acrobot Pixels"}  # label(): the paper's names
# action_names(): what CartPole-v1's and Acrobot-v1's actions do (gymnasium's docs of the two classes)
_ACTION_NAMES = {"cartpole": ("push left", "push right"), "acrobot": ("torque -1", "torque 0", "torque +1")}
MAX_STEPS = 500
#: a gymnasium id without a time limit is cut after this many steps wherever vkd steps it (an evaluation,
#: a video, a trace), so none runs forever; its own time limit, where it has one, is the one
NO_LIMIT_STEPS = 10_000
#: render_fps() of an env whose metadata has no usable ``render_fps``; also control_rate_hz()'s last resort
DEFAULT_FPS = 30.0
GENERIC_ID = "vkd/Pixels-v0"  # any gymnasium id with rgb_array render and Discrete actions: GymPixelEnv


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
        self.step_limit = MAX_STEPS  # where vkd's own loops stop an episode (registered ids truncate here too)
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
        #: False: reset/step skip the observation (return None) and only render; for a publisher of
        #: full-size renders alone (env_node ``publish:=frames frame_format:=rgb8``), which never reads it
        self.observe = True

    def _frame(self) -> np.ndarray:
        if self._fast is not None:
            return self._fast.frame(np.asarray(self.base.state, dtype=np.float64))
        self.last_rgb = self.base.render()  # kept: render() returns it instead of drawing the same state twice
        return to_frame(self.last_rgb) if self.observe else None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        state, info = self.base.reset(seed=seed, options=options)
        frame = self._frame()
        obs = self.stack.reset(frame) if self.observe else None
        return obs, {**info, "state": np.asarray(state, dtype=np.float32)}

    def step(self, action):
        state, reward, terminated, truncated, info = self.base.step(action)
        frame = self._frame()
        obs = self.stack.push(frame) if self.observe else None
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


def _import_module_of(env_id: str) -> str:
    """``"module:Name-v0"`` (gymnasium.make's form) imports ``module`` (which registers the id); the id is returned."""
    if ":" not in env_id:
        return env_id
    module, name = env_id.split(":", 1)
    import importlib

    if not module or module.startswith(".") or not name:
        raise VkdError(f"env {env_id!r} is not 'module:Name-v0' (an absolute module name and an id)",
                       "write e.g. 'my_package.envs:MyTask-v0', or drop the 'module:' prefix")
    try:
        importlib.import_module(module)
    except ImportError as e:
        raise VkdError(f"env {env_id!r}: module {module!r} cannot be imported ({e})",
                       f"install the package that provides {module!r}, or drop the 'module:' prefix") from None
    except (Exception, SystemExit) as e:  # the module's own code failed (or exited) while importing
        raise VkdError(f"env {env_id!r}: importing module {module!r} failed ({type(e).__name__}: {e})",
                       f"fix {module!r} (import it in Python to see where), or drop the 'module:' prefix") from None
    return name


def _gym_spec(env_id: str):
    """The registered gymnasium spec of ``env_id``, or a VkdError that names it; refuses ids that cannot render
    ``rgb_array`` (their class's ``metadata["render_modes"]``) before anything is built."""
    if not isinstance(env_id, str) or not env_id:
        raise VkdError(f"env must be a vkd name or a gymnasium id (a string), got {env_id!r}",
                       f"use one of {', '.join(ENV_IDS)}, or a registered gymnasium id such as 'LunarLander-v3'")
    name = _import_module_of(env_id)
    if name == GENERIC_ID:
        raise VkdError(f"{GENERIC_ID} cannot wrap itself", "give the id of the env to see through pixels, "
                       f"e.g. gymnasium.make({GENERIC_ID!r}, env_id='LunarLander-v3')")
    try:
        env_spec = gym.spec(name)
    except gym.error.Error as e:
        raise VkdError(f"unknown env {env_id!r}: not a vkd name ({', '.join(ENV_IDS)}) and not a registered gymnasium "
                       f"id ({e})", "check the spelling (`python -c 'import gymnasium; gymnasium.pprint_registry()'` "
                       "lists the ids); an env from another package is registered by importing it first "
                       "('module:Name-v0' does that)") from e
    if isinstance(env_spec.entry_point, str):
        try:
            from gymnasium.envs.registration import load_env_creator

            creator = load_env_creator(env_spec.entry_point)
        except ImportError as e:
            raise VkdError(f"{env_id}: its entry point {env_spec.entry_point} cannot be imported ({e})",
                           _missing_fix(env_id)) from e
        except gym.error.DependencyNotInstalled as e:
            raise VkdError(f"{env_id} needs a package that is not installed ({e})", _missing_fix(env_id)) from e
    else:
        creator = env_spec.entry_point
    modes = getattr(creator, "metadata", None)
    modes = modes.get("render_modes") if isinstance(modes, dict) else None
    if modes is not None and "rgb_array" not in modes:
        raise _no_rgb(env_id, modes)
    return env_spec


def _missing_fix(env_id: str) -> str:
    if "LunarLander" in env_id or "BipedalWalker" in env_id or "CarRacing" in env_id:
        return "pip install box2d==2.3.10 (pinned in requirements.txt; `make setup` installs it)"
    return f"install the package {env_id} needs (gymnasium's message above names it)"


def _no_rgb(env_id: str, modes) -> VkdError:
    return VkdError(f"{env_id} cannot render rgb_array frames (its render modes: {list(modes)}), and the pixel "
                    "observation is made from them", "use an env whose metadata['render_modes'] has 'rgb_array'")


def _check_actions(env_id: str, space) -> int:
    """The number of actions of a ``Discrete`` action space starting at 0; anything else is refused."""
    if not isinstance(space, spaces.Discrete) or int(space.start) != 0:
        raise VkdError(f"{env_id} has action space {space}; vkd's policies choose one of n actions, so a pixel env "
                       "needs Discrete(n) (starting at 0)",
                       "use an env with a Discrete action space (e.g. LunarLander-v3, CartPole-v1, MountainCar-v0), or "
                       "the env's discrete variant where it has one")
    return int(space.n)


class GymPixelEnv(gym.Env):
    """Any registered gymnasium env (``rgb_array`` render, ``Discrete`` actions) seen through the observation contract.

    ``gymnasium.make("vkd/Pixels-v0", env_id="LunarLander-v3", render_mode=None, env_kwargs=None)``. The wrapped
    env is ``gymnasium.make(env_id, render_mode="rgb_array", **env_kwargs)``, so it keeps its own time limit
    (its id's ``max_episode_steps``, or ``env_kwargs={"max_episode_steps": n}``) and checker wrappers;
    ``vkd/Pixels-v0`` itself has no time limit, so truncation is the wrapped env's, once.

    * observation: uint8 [4, 84, 84] — :class:`~vkd_env.contract.FrameStack` of ``contract.frame`` of the wrapped
      env's ``render()`` after each ``reset``/``step`` (reset padding: the reset frame 4 times);
    * ``reset(seed=s)``, rewards, ``terminated``, ``truncated``, ``info``: the wrapped env's;
    * ``info["state"]``: the wrapped env's observation as float32, when its observation space is a flat
      (1-D) ``Box``; otherwise there is no ``"state"`` (``state_space`` is then ``None``);
    * ``render()`` (``render_mode="rgb_array"``): the wrapped env's RGB frame the newest observation was made
      from (kept, not drawn again);
    * ``max_episode_steps``, ``reward_threshold``: the wrapped id's (``None`` where it has none).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, env_id: str | None = None, render_mode: str | None = None, env_kwargs: dict | None = None):
        if env_id is None:
            raise VkdError(f"{GENERIC_ID} needs env_id, the gymnasium id to see through pixels",
                           f"gymnasium.make({GENERIC_ID!r}, env_id='LunarLander-v3')")
        if render_mode not in (None, "rgb_array"):
            raise VkdError(f"{GENERIC_ID} ({env_id}): render_mode={render_mode!r} is not supported",
                           "use render_mode='rgb_array' (render() returns the wrapped env's frame) or None")
        env_kwargs = dict(env_kwargs or {})
        if "render_mode" in env_kwargs:
            raise VkdError(f"{GENERIC_ID} ({env_id}): env_kwargs may not set render_mode (the wrapped env always "
                           "renders rgb_array)", "drop render_mode from env_kwargs")
        wrapped_spec = _gym_spec(env_id)
        self.env_id = env_id
        self.render_mode = render_mode
        try:
            self.base = gym.make(env_id, render_mode="rgb_array", **env_kwargs)
        except gym.error.DependencyNotInstalled as e:
            raise VkdError(f"{env_id} needs a package that is not installed ({e})", _missing_fix(env_id)) from e
        try:
            if self.base.render_mode != "rgb_array":
                raise _no_rgb(env_id, self.base.metadata.get("render_modes", []))
            self.n_actions = _check_actions(env_id, self.base.action_space)
        except VkdError:
            self.base.close()
            raise
        self.action_space = self.base.action_space
        self.contract = DEFAULT
        self.observation_space = spaces.Box(0, 255, self.contract.shape, dtype=np.uint8)
        inner = self.base.observation_space
        flat = isinstance(inner, spaces.Box) and len(inner.shape) == 1
        self.state_space = spaces.Box(inner.low.astype(np.float32), inner.high.astype(np.float32),
                                      dtype=np.float32) if flat else None
        self.metadata = {**type(self).metadata, "render_fps": render_fps(self)}
        self.max_episode_steps = self.base.spec.max_episode_steps if self.base.spec is not None else None
        self.step_limit = self.max_episode_steps or NO_LIMIT_STEPS  # where vkd's own loops stop an episode
        self.reward_threshold = _threshold(wrapped_spec.reward_threshold)
        self.stack = FrameStack(self.contract)
        self.last_rgb: np.ndarray | None = None  # the wrapped env's RGB render behind the newest frame

    def _frame(self) -> np.ndarray:
        rgb = self.base.render()
        if not (isinstance(rgb, np.ndarray) and rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3
                and rgb.shape[0] >= 1 and rgb.shape[1] >= 1):
            got = f"{type(rgb).__name__} {getattr(rgb, 'dtype', '')} {getattr(rgb, 'shape', '')}".strip()
            raise VkdError(f"{self.env_id}: render() gave {got}, not an RGB frame (uint8 [H, W, 3])",
                           "use an env whose rgb_array render returns uint8 [H, W, 3]")
        self.last_rgb = rgb.copy()  # owned: a renderer may reuse its buffer
        return self.contract.frame(self.last_rgb, "rgb8")

    def _info(self, state, info: dict) -> dict:
        if self.state_space is None:
            return dict(info)
        return {**info, "state": np.asarray(state, dtype=np.float32)}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        state, info = self.base.reset(seed=seed, options=options)
        return self.stack.reset(self._frame()), self._info(state, info)

    def step(self, action):
        state, reward, terminated, truncated, info = self.base.step(action)
        obs = self.stack.push(self._frame())
        return obs, float(reward), bool(terminated), bool(truncated), self._info(state, info)

    def render(self):
        """The wrapped env's RGB frame (uint8 [H, W, 3]) the newest observation was made from; ``None`` unless
        ``render_mode="rgb_array"`` or before the first reset."""
        if self.render_mode != "rgb_array":
            return None
        return self.last_rgb

    def close(self) -> None:
        if hasattr(self, "base"):
            self.base.close()


class TaskSpec(NamedTuple):
    """What a task is, for code that must not hard-code the two builtin ones."""

    id: str  # the vkd id of a builtin (vkd/CartPolePixels-v0), else the wrapped gymnasium id (LunarLander-v3)
    n_actions: int
    reward_threshold: float | None


def _builtin(env) -> str | None:
    """The vkd name (cartpole|acrobot) of a vkd name or vkd id, else None."""
    if env in ENV_IDS:
        return env
    return next((name for name, env_id in ENV_IDS.items() if env_id == env), None)


_BUILTIN_ACTIONS: dict[str, int] = {}


def _threshold(value) -> float | None:
    return None if value is None else float(value)


def spec(env, **env_kwargs) -> TaskSpec:
    """(id, number of actions, reward threshold or None) of a vkd name (``"cartpole"``), a vkd id, any gymnasium id
    :func:`make` accepts (``"LunarLander-v3"``; ``env_kwargs`` as for ``make``), or an env made by them.
    ``make(spec(x).id)`` makes the same task again. Refuses what :class:`GymPixelEnv` refuses (VkdError)."""
    if isinstance(env, gym.Env):
        u = env.unwrapped
        if isinstance(u, PixelEnv):
            return spec(u.env_name)
        if isinstance(u, GymPixelEnv):
            return TaskSpec(u.env_id, u.n_actions, u.reward_threshold)
        env_id = u.spec.id if u.spec is not None else type(u).__name__
        return TaskSpec(env_id, _check_actions(env_id, env.action_space),
                        _threshold(u.spec.reward_threshold) if u.spec is not None else None)
    name = _builtin(env) if isinstance(env, str) else None
    if name is not None:
        if name not in _BUILTIN_ACTIONS:
            _BUILTIN_ACTIONS[name] = int(base_class(name)().action_space.n)
        return TaskSpec(ENV_IDS[name], _BUILTIN_ACTIONS[name], THRESHOLDS[name])
    wrapped_spec = _gym_spec(env)
    base = _make_plain(env, "spec", env_kwargs)
    try:
        return TaskSpec(env, _check_actions(env, base.action_space), _threshold(wrapped_spec.reward_threshold))
    finally:
        base.close()


def _make_plain(env_id: str, caller: str, env_kwargs: dict) -> gym.Env:
    """``gymnasium.make(env_id, **env_kwargs)`` without rendering, to ask the task a question (its action space,
    its time step); a missing dependency is a VkdError. ``env_id`` has passed :func:`_gym_spec`."""
    if "render_mode" in env_kwargs:
        raise VkdError(f"{caller}(): env_kwargs may not set render_mode", "drop render_mode")
    try:
        return gym.make(env_id, **env_kwargs)  # no render: the action space is all that is asked
    except gym.error.DependencyNotInstalled as e:
        raise VkdError(f"{env_id} needs a package that is not installed ({e})", _missing_fix(env_id)) from e


def frame_tag(env: str) -> str:
    """The env part of env_node's frame ids ``vkd/<tag>/<episode>/<t>``: a builtin's short name (cartpole),
    else the gymnasium id with ``/`` made ``_`` (so a namespaced id such as ``ALE/Pong-v5`` stays one part)."""
    name = _builtin(env)
    return name if name is not None else env.replace("/", "_")


def n_actions(env, **env_kwargs) -> int:
    """The number of actions of a task (see :func:`spec`)."""
    return spec(env, **env_kwargs).n_actions


def _name(env) -> str | None:
    """The builtin's vkd name of a vkd name, vkd id or an env made from them (a :class:`PixelEnv`), else None."""
    if isinstance(env, gym.Env):
        u = env.unwrapped
        return u.env_name if isinstance(u, PixelEnv) else None
    return _builtin(env) if isinstance(env, str) else None


def label(env) -> str:
    """How reports and figures name a task: a builtin's label (``"CartPole Pixels"``), else the id as given
    (``"LunarLander-v3"``). Nothing is made or imported, so results of a task not installed here are labelled too."""
    name = _builtin(env) if isinstance(env, str) else None
    return _LABELS[name] if name is not None else str(env)


class _Task(NamedTuple):
    n_actions: int
    base: gym.Env  # the task's own unwrapped gymnasium env (CartPoleEnv, LunarLander, ...)
    made: gym.Env | None  # made here for the question, to be closed; None for an env the caller passed


def _task(env, caller: str, env_kwargs: dict) -> _Task:
    """The task's own gymnasium env behind a vkd name, vkd id, gymnasium id or an env made by :func:`make`
    (refused as :func:`spec` refuses: unknown, no ``rgb_array`` render, not ``Discrete``): a builtin's v1 class,
    a :class:`GymPixelEnv`'s wrapped env, made without rendering when a name or id is given."""
    if isinstance(env, gym.Env):
        u = env.unwrapped
        if isinstance(u, PixelEnv):
            return _Task(int(u.base.action_space.n), u.base, None)
        if isinstance(u, GymPixelEnv):  # also from its own __init__, once n_actions is known
            return _Task(u.n_actions, u.base.unwrapped, None)
        return _Task(spec(env).n_actions, u, None)
    name = _builtin(env) if isinstance(env, str) else None
    if name is not None:
        base = base_class(name)()
        return _Task(int(base.action_space.n), base, base)
    _gym_spec(env)
    made = _make_plain(env, caller, env_kwargs)
    try:
        return _Task(_check_actions(env, made.action_space), made.unwrapped, made)
    except VkdError:
        made.close()
        raise


def _positive(value) -> float | None:
    """``value`` as a float if it is a finite number above 0, else None (a missing or odd attribute)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        return None
    value = float(value)
    return value if np.isfinite(value) and value > 0 else None


def action_names(env, **env_kwargs) -> tuple[str, ...]:
    """What each action does, for captions (``vkd video``): a builtin's (``("push left", "push right")``); for any
    other task the names its env gives itself through ``get_action_meanings()`` (the convention of ALE's Atari
    envs: ``"NOOP"``, ``"FIRE"``, ...) when they are one per action; else ``"action 0"``, ``"action 1"``, ... (most
    gymnasium envs, LunarLander-v3 among them, name their actions only in their docs)."""
    name = _name(env)
    if name is not None:
        return _ACTION_NAMES[name]
    task = _task(env, "action_names", env_kwargs)
    try:
        n = task.n_actions
        meanings = getattr(task.base, "get_action_meanings", None)
        try:
            names = tuple(str(x) for x in meanings()) if callable(meanings) else None
        except Exception:  # noqa: BLE001 - an env's own helper that fails: the generic names will do
            names = None
        return names if names is not None and len(names) == n else tuple(f"action {k}" for k in range(n))
    finally:
        if task.made is not None:
            task.made.close()


def render_fps(env, **env_kwargs) -> float:
    """The rate the task's own renders are meant to be shown at (its ``metadata["render_fps"]``: CartPole 50,
    Acrobot 15, LunarLander 50), the default fps of a video of it; :data:`DEFAULT_FPS` (30) if it has none."""
    name = _name(env)
    if name is not None:  # the class attribute: nothing to make
        return _positive(base_class(name).metadata.get("render_fps")) or DEFAULT_FPS
    task = _task(env, "render_fps", env_kwargs)
    try:
        return _positive(task.base.metadata.get("render_fps")) or DEFAULT_FPS
    finally:
        if task.made is not None:
            task.made.close()


def control_rate_hz(env, **env_kwargs) -> float:
    """Actions per second the task's dynamics take (what a controller must sustain on a real one): 1 / its
    unwrapped env's time step, ``dt`` (Acrobot-v1 0.2 s: 5 Hz; MuJoCo envs: frame_skip x timestep) or else
    ``tau`` (CartPole-v1 0.02 s: 50 Hz); an env with neither steps at its ``metadata["render_fps"]``
    (LunarLander-v3: 50, the rate its physics steps at); with none of them :data:`DEFAULT_FPS` (30 Hz)."""
    task = _task(env, "control_rate_hz", env_kwargs)
    try:
        for attribute in ("dt", "tau"):
            try:
                step = _positive(getattr(task.base, attribute, None))
            except Exception:  # noqa: BLE001 - a property that cannot answer before reset: try the next
                step = None
            if step is not None:
                return 1.0 / step
        return _positive(task.base.metadata.get("render_fps")) or DEFAULT_FPS
    finally:
        if task.made is not None:
            task.made.close()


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
    if GENERIC_ID not in gym.registry:  # no max_episode_steps: the wrapped env's time limit is the one
        gym.register(id=GENERIC_ID, entry_point="vkd_env.envs:GymPixelEnv")


def make(env: str, renderer: str = "fast", **kwargs) -> gym.Env:
    """``gymnasium.make`` of a task: a vkd name (cartpole|acrobot) or vkd id gives that id (``renderer``: "fast" or
    "gymnasium"); any other gymnasium id gives ``vkd/Pixels-v0`` wrapping it (:class:`GymPixelEnv`; its frames are
    always the wrapped env's own render, so ``renderer`` has no choice to make there). ``kwargs`` go to
    ``gymnasium.make`` (e.g. ``render_mode="rgb_array"``; for a gymnasium id also ``env_kwargs={...}`` for the
    wrapped env)."""
    register()
    name = _builtin(env) if isinstance(env, str) else None
    if name is not None:
        return gym.make(ENV_IDS[name], renderer=renderer, **kwargs)
    if renderer not in ("fast", "gymnasium"):
        raise VkdError(f"renderer must be 'fast' or 'gymnasium', got {renderer!r}", "use renderer='fast' (default)")
    _gym_spec(env)  # an unknown or unrenderable id is refused here, with its name
    return gym.make(GENERIC_ID, env_id=env, **kwargs)
