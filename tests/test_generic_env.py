"""Any gymnasium pixel env (``vkd/Pixels-v0``): a toy task vkd does not ship, LunarLander-v3, and the refusals."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

import vkd_env
from vkd_env import envs
from vkd_env.contract import DEFAULT, FrameStack, stack_frames
from vkd_env.errors import VkdError

TOY = "vkd_test/Dot-v0"
TOY_STEPS = 6  # the toy's own time limit


class DotEnv(gym.Env):
    """A 2-action task vkd does not ship: a red dot on an 8-cell track in a 48x64 RGB frame.

    Action 0 moves it left, 1 right; reaching either end terminates (+1 at the right end). ``reset`` draws the
    start cell (2..5) and the dot's row (0..5) from the seeded generator, so seeds give different frames."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    H, W, CELLS = 48, 64, 8

    def __init__(self, render_mode=None):
        self.render_mode = render_mode
        self.action_space = spaces.Discrete(2)
        self.observation_space = spaces.Box(0.0, 7.0, (2,), dtype=np.float32)
        self.pos, self.row = 3, 0

    def _obs(self):
        return np.array([self.pos, self.row], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = int(self.np_random.integers(2, 6))
        self.row = int(self.np_random.integers(0, 6))
        return self._obs(), {"toy": True}

    def step(self, action):
        self.pos += 1 if int(action) == 1 else -1
        terminated = self.pos in (0, self.CELLS - 1)
        return self._obs(), float(self.pos == self.CELLS - 1), terminated, False, {"toy": True}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        frame = np.full((self.H, self.W, 3), 255, dtype=np.uint8)
        y, x = 4 + 6 * self.row, 8 * self.pos
        frame[y:y + 6, x:x + 8] = (200, 30, 30)
        frame[-2:, :, :] = 0  # the floor
        return frame


class HumanOnlyEnv(DotEnv):
    metadata = {"render_modes": ["human"], "render_fps": 10}


class BlankRenderEnv(DotEnv):
    """Says it renders rgb_array, but gives nothing."""

    def render(self):
        return None


for _id, _cls in ((TOY, DotEnv), ("vkd_test/HumanOnly-v0", HumanOnlyEnv), ("vkd_test/Blank-v0", BlankRenderEnv)):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_cls, max_episode_steps=TOY_STEPS)


def make_toy(**kwargs):
    return gym.make("vkd/Pixels-v0", env_id=TOY, render_mode="rgb_array", **kwargs)


def test_the_toy_passes_check_env_through_vkd_pixels():
    env = make_toy()
    check_env(env.unwrapped)  # with the render check
    assert env.observation_space == spaces.Box(0, 255, (4, 84, 84), dtype=np.uint8)
    assert env.action_space == spaces.Discrete(2)
    # one time limit, the toy's own: vkd/Pixels-v0 adds none
    assert env.spec.max_episode_steps is None and env.unwrapped.max_episode_steps == TOY_STEPS
    assert not any(isinstance(w, gym.wrappers.TimeLimit) for w in _chain(env))
    assert sum(isinstance(w, gym.wrappers.TimeLimit) for w in _chain(env.unwrapped.base)) == 1


def _chain(env):
    while True:
        yield env
        if not isinstance(env, gym.Wrapper):
            return
        env = env.env


def toy_reference(seed: int, actions) -> tuple[list[np.ndarray], list]:
    """The toy's own render() frames (and step results) for one episode, from a toy made by gymnasium directly."""
    ref = gym.make(TOY, render_mode="rgb_array")
    state, _ = ref.reset(seed=seed)
    frames, results = [ref.render()], [state]
    for a in actions:
        state, r, term, trunc, _ = ref.step(a)
        frames.append(ref.render())
        results.append((state, r, term, trunc))
        if term or trunc:
            break
    ref.close()
    return frames, results


@pytest.mark.parametrize("seed", [0, 1, 7, 42])
def test_the_observation_is_the_contract_applied_to_the_toys_own_frames_byte_for_byte(seed):
    actions = np.random.default_rng(seed).integers(2, size=TOY_STEPS)
    frames, results = toy_reference(seed, actions)
    want = stack_frames(frames)  # the contract's own stacking of the raw frames
    env = make_toy()
    obs, info = env.reset(seed=seed)
    got, rgb = [obs], [env.render()]
    np.testing.assert_array_equal(info["state"], results[0])
    assert info["state"].dtype == np.float32 and info["toy"] is True
    for t, a in enumerate(actions[: len(frames) - 1], start=1):
        obs, r, term, trunc, info = env.step(int(a))
        got.append(obs)
        rgb.append(env.render())
        state, r_ref, term_ref, trunc_ref = results[t]
        assert (r, term, trunc) == (r_ref, term_ref, trunc_ref)
        np.testing.assert_array_equal(info["state"], state)
    assert len(got) == len(want)
    for t in range(len(want)):
        assert got[t].dtype == np.uint8 and got[t].tobytes() == want[t].tobytes(), f"step {t}"
        assert np.array_equal(rgb[t], frames[t]), f"render() at step {t} is not the frame behind the observation"
    # and the same by hand with the contract's FrameStack: the reset frame padded 4 times
    stack = FrameStack(DEFAULT)
    assert np.array_equal(got[0], stack.reset(DEFAULT.frame(frames[0])))
    assert all(np.array_equal(got[0][0], got[0][k]) for k in range(4))
    if len(frames) > 1:
        assert np.array_equal(got[1], stack.push(DEFAULT.frame(frames[1])))


def test_the_toy_frames_show_the_dot_moving():
    """A byte-for-byte test could pass on blank frames; this one cannot."""
    env = make_toy()
    env.reset(seed=0)
    obs, *_ = env.step(1)
    assert obs[-1].min() < 150 and not np.array_equal(obs[-1], obs[-2])


def test_toy_seeding_is_reproducible():
    def episode(seed):
        env = make_toy()
        out = [env.reset(seed=seed)[0]]
        for a in (1, 0, 1, 1, 0, 1):
            obs, _, term, trunc, _ = env.step(a)
            out.append(obs)
            if term or trunc:
                break
        return np.stack(out)

    assert np.array_equal(episode(3), episode(3))
    assert any(not np.array_equal(episode(3)[0], episode(s)[0]) for s in (4, 5, 6, 8))


def test_toy_termination_and_truncation_are_the_toys():
    env = make_toy()
    env.reset(seed=0)
    start = env.unwrapped.base.unwrapped.pos
    results = [env.step(1)[2:4] for _ in range(7 - start)]  # walk right to the end
    assert results[-1] == (True, False) and all(r == (False, False) for r in results[:-1])
    # back and forth never ends it: the toy's own time limit truncates at exactly TOY_STEPS
    env.reset(seed=0)
    results = [env.step(t % 2)[2:4] for t in range(TOY_STEPS)]
    assert results[-1] == (False, True) and all(r == (False, False) for r in results[:-1])
    # the wrapped env's limit can be set through env_kwargs
    short = make_toy(env_kwargs={"max_episode_steps": 2})
    short.reset(seed=0)
    assert [short.step(t % 2)[2:4] for t in range(2)] == [(False, False), (False, True)]


def test_make_and_spec_take_vkd_names_vkd_ids_and_gymnasium_ids():
    assert isinstance(vkd_env.make("cartpole").unwrapped, vkd_env.PixelEnv)
    assert vkd_env.make("vkd/AcrobotPixels-v0").unwrapped.env_name == "acrobot"
    toy = vkd_env.make(TOY)
    assert isinstance(toy.unwrapped, envs.GymPixelEnv) and toy.unwrapped.env_id == TOY
    assert envs.spec("cartpole") == ("vkd/CartPolePixels-v0", 2, 475.0)
    assert envs.spec("vkd/AcrobotPixels-v0") == ("vkd/AcrobotPixels-v0", 3, -100.0)
    assert envs.spec(TOY) == (TOY, 2, None) and envs.n_actions(TOY) == 2
    assert envs.spec(toy) == envs.spec(TOY) and envs.spec(vkd_env.make("acrobot")) == envs.spec("acrobot")
    assert envs.n_actions(gym.make("CartPole-v1")) == 2
    assert envs.spec(envs.spec("cartpole").id) == envs.spec("cartpole")  # make(spec(x).id) is x again


def test_generic_cartpole_sees_what_the_builtin_reference_renderer_sees():
    """CartPole-v1 through vkd/Pixels-v0 gives the very observations of vkd/CartPolePixels-v0's gymnasium path."""
    generic, builtin = vkd_env.make("CartPole-v1"), vkd_env.make("cartpole", renderer="gymnasium")
    assert generic.unwrapped.max_episode_steps == 500
    for seed in (0, 1):
        a, ia = generic.reset(seed=seed)
        b, ib = builtin.reset(seed=seed)
        assert np.array_equal(a, b) and np.array_equal(ia["state"], ib["state"])
        for t in range(30):
            ra, rb = generic.step(t % 2), builtin.step(t % 2)
            assert np.array_equal(ra[0], rb[0]) and ra[1:4] == rb[1:4]
            if ra[2] or ra[3]:
                break


# ----------------------------------------------------------------------------- LunarLander-v3 (box2d)
def test_lunar_lander_through_vkd_pixels():
    pytest.importorskip("Box2D", reason="LunarLander-v3 needs box2d (requirements.txt pins box2d==2.3.10)")
    env = gym.make("vkd/Pixels-v0", env_id="LunarLander-v3", render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=True)  # (render: checked on the toy; one frame below)
    assert env.action_space == spaces.Discrete(4) and envs.spec("LunarLander-v3") == ("LunarLander-v3", 4, 200.0)
    assert env.unwrapped.max_episode_steps == 1000 and env.spec.max_episode_steps is None
    first, info = env.reset(seed=5)
    again, info2 = env.reset(seed=5)
    assert np.array_equal(first, again) and np.array_equal(info["state"], info2["state"])
    assert info["state"].shape == (8,) and info["state"].dtype == np.float32
    assert env.render().shape == (400, 600, 3)
    other, info3 = env.reset(seed=6)
    assert not np.array_equal(info["state"], info3["state"])
    env.reset(seed=5)
    env.action_space.seed(5)
    for t in range(1, 1001):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8 and info["state"].shape == (8,)
        if terminated or truncated:
            break
    assert terminated or truncated
    assert truncated == (t == 1000) and t <= 1000
    assert np.array_equal(obs[-1], DEFAULT.frame(env.render()))  # the newest frame is render()'s


# ----------------------------------------------------------------------------- refusals
@pytest.mark.parametrize("env_id", ["Pendulum-v1", "MountainCarContinuous-v0"])
def test_a_continuous_action_space_is_refused_naming_the_id_and_the_space(env_id):
    with pytest.raises(VkdError) as e:
        gym.make("vkd/Pixels-v0", env_id=env_id)
    assert env_id in e.value.problem and "Box(" in e.value.problem and "Discrete" in e.value.problem and e.value.fix
    with pytest.raises(VkdError, match=env_id):
        envs.spec(env_id)


def test_an_unknown_id_is_refused_clearly():
    with pytest.raises(VkdError) as e:
        vkd_env.make("CartPol-v1")
    assert "unknown env 'CartPol-v1'" in e.value.problem and "CartPole" in e.value.problem and e.value.fix
    for bad in ("NoSuchEnv-v0", "nowhere/Thing-v0"):
        with pytest.raises(VkdError, match="unknown env"):
            gym.make("vkd/Pixels-v0", env_id=bad)
    with pytest.raises(VkdError, match="needs env_id"):
        gym.make("vkd/Pixels-v0")
    with pytest.raises(VkdError, match="cannot wrap itself"):
        vkd_env.make("vkd/Pixels-v0")


def test_an_env_that_cannot_render_rgb_array_is_refused():
    with pytest.raises(VkdError) as e:
        gym.make("vkd/Pixels-v0", env_id="vkd_test/HumanOnly-v0")
    assert "vkd_test/HumanOnly-v0" in e.value.problem and "rgb_array" in e.value.problem and e.value.fix
    blank = gym.make("vkd/Pixels-v0", env_id="vkd_test/Blank-v0")
    with pytest.raises(VkdError, match="vkd_test/Blank-v0: render\\(\\) gave NoneType"):
        blank.reset(seed=0)
