"""Issue 16, "nothing hard-codes the two tasks": what vkd says about a task (its label in reports, its action
names in videos, its control rate against a QPU, its render rate) comes from :mod:`vkd_env.envs` for the two
builtins and for any gymnasium id alike, and the commands that need shipped models take any ``--env`` and
refuse one without them by name, before any work.

The builtins must keep the values the per-module tables had (``report.ENV_LABELS``, ``video.ACTION_NAMES``,
``device.CONTROL_RATES_HZ``); any other task gets the generic rule: its id as label, the names its env gives
itself (``get_action_meanings()``) or ``action k``, ``1 / dt`` (or ``1 / tau``) of its unwrapped env, else its
``render_fps``, else 30. Tasks here: ``tests/toyenv.py``'s ToyReach (no time step, ``render_fps`` 20), two
toy variants registered below (one with ``dt`` and named actions, one with neither ``dt`` nor ``render_fps``)
and LunarLander-v3 (box2d, pinned). "Missing shipped model" is tested with ``VKD_HOME`` pointing at an empty
checkout, never with the real ``models/`` (a LunarLander teacher may appear there at any time).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import toyenv
import vkd_env
from vkd_env import envs
from vkd_env.errors import VkdError

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
VKD = str(Path(sys.executable).parent / "vkd")
TOY = "toyenv:ToyReach-v0"
CARTPOLE_TEACHER = ROOT / "models" / "teachers" / "cartpole_seed0.pt"


class ToyTimed(toyenv.ToyReach):
    """ToyReach with a physical time step and names for its actions, as MuJoCo's ``dt`` and ALE's
    ``get_action_meanings()`` give them."""

    dt = 0.125

    def get_action_meanings(self):
        return ["LEFT", "RIGHT"]


class ToyBare(toyenv.ToyReach):
    """ToyReach without ``render_fps`` and with action names that do not match its actions (one name, two
    actions): the defaults must apply."""

    metadata = {"render_modes": ["rgb_array"]}

    def get_action_meanings(self):
        return ["ONLY"]


class ToyForever(toyenv.ToyReach):
    """ToyReach that never ends an episode, registered without a time limit."""

    def step(self, action):
        obs, reward, _, _, info = super().step(action)
        return obs, reward, False, False, info


for _id, _cls in (("vkdtest/ToyTimed-v0", ToyTimed), ("vkdtest/ToyBare-v0", ToyBare)):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_cls, max_episode_steps=40)
class ToyStrip(toyenv.ToyReach):
    """ToyReach rendering a 2 x 600 strip (enlarged to fit the input panel it would be ~120 000 pixels wide)."""

    def render(self):
        return np.repeat(super().render()[:2, :, :], 10, axis=1)[:, :600]


class ToyFast(toyenv.ToyReach):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 1e9}


for _id, _cls in (("vkdtest/ToyStrip-v0", ToyStrip), ("vkdtest/ToyFast-v0", ToyFast)):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_cls, max_episode_steps=40)
if "vkdtest/ToyForever-v0" not in gym.registry:
    gym.register(id="vkdtest/ToyForever-v0", entry_point=ToyForever)  # no max_episode_steps


# ----------------------------------------------------------------------------- the tables, moved into envs.py
def test_the_builtins_keep_their_labels_action_names_and_rates():
    assert envs.BUILTINS == ("cartpole", "acrobot")
    for env in ("cartpole", "vkd/CartPolePixels-v0"):
        assert envs.label(env) == "CartPole Pixels"
        assert envs.action_names(env) == ("push left", "push right")
        assert envs.control_rate_hz(env) == 50.0  # CartPole-v1's tau, 0.02 s
        assert envs.render_fps(env) == 50.0
    for env in ("acrobot", "vkd/AcrobotPixels-v0"):
        assert envs.label(env) == "Acrobot Pixels"
        assert envs.action_names(env) == ("torque -1", "torque 0", "torque +1")
        assert envs.control_rate_hz(env) == 5.0  # Acrobot-v1's dt, 0.2 s
        assert envs.render_fps(env) == 15.0
    made = vkd_env.make("acrobot")
    try:  # an env made by make() answers as its name does
        assert (envs.action_names(made), envs.control_rate_hz(made), envs.render_fps(made)) == \
            (("torque -1", "torque 0", "torque +1"), 5.0, 15.0)
    finally:
        made.close()


def test_any_other_task_gets_the_generic_values():
    assert envs.label(TOY) == TOY and envs.label("LunarLander-v3") == "LunarLander-v3"
    assert envs.label("NotInstalledHere-v9") == "NotInstalledHere-v9"  # a label needs no env: results from elsewhere
    # ToyReach: no dt, no tau, no action names: its render_fps (20) is its rate
    assert envs.action_names(TOY) == ("action 0", "action 1")
    assert envs.control_rate_hz(TOY) == 20.0 and envs.render_fps(TOY) == 20.0
    # a time step and named actions of its own
    assert envs.action_names("vkdtest/ToyTimed-v0") == ("LEFT", "RIGHT")
    assert envs.control_rate_hz("vkdtest/ToyTimed-v0") == 8.0 and envs.render_fps("vkdtest/ToyTimed-v0") == 20.0
    # neither: the documented default, and names that do not fit the actions are not used
    assert envs.action_names("vkdtest/ToyBare-v0") == ("action 0", "action 1")
    assert envs.control_rate_hz("vkdtest/ToyBare-v0") == envs.DEFAULT_FPS == 30.0
    assert envs.render_fps("vkdtest/ToyBare-v0") == 30.0
    # LunarLander-v3: four unnamed actions, physics at its FPS of 50
    assert envs.action_names("LunarLander-v3") == ("action 0", "action 1", "action 2", "action 3")
    assert envs.control_rate_hz("LunarLander-v3") == 50.0 and envs.render_fps("LunarLander-v3") == 50.0
    # CartPole-v1 through the generic route: its tau still gives its rate; its actions have no names of their own
    assert envs.control_rate_hz("CartPole-v1") == 50.0 and envs.action_names("CartPole-v1") == ("action 0", "action 1")
    made = vkd_env.make("vkdtest/ToyTimed-v0")
    try:
        assert envs.action_names(made) == ("LEFT", "RIGHT") and envs.control_rate_hz(made) == 8.0
        assert made.metadata["render_fps"] == 20.0
    finally:
        made.close()


def test_a_task_vkd_cannot_serve_is_refused_by_the_new_functions():
    for ask in (envs.action_names, envs.control_rate_hz, envs.render_fps):
        with pytest.raises(VkdError, match="unknown env 'Nope-v0'"):
            ask("Nope-v0")
        with pytest.raises(VkdError, match="Discrete"):
            ask("MountainCarContinuous-v0")


def test_the_old_tables_are_gone_and_no_second_copy_is_left():
    from vkd_policy import device, paths
    from vkd_train.learn import report, video

    assert not hasattr(report, "ENV_LABELS") and not hasattr(video, "ACTION_NAMES")
    assert not hasattr(device, "CONTROL_RATES_HZ") and not hasattr(paths, "ENV_NAMES")
    src = ROOT / "ros2_ws" / "src"
    for path in (src / "vkd_train/vkd_train/learn/report.py", src / "vkd_train/vkd_train/learn/video.py",
                 src / "vkd_policy/vkd_policy/device.py", src / "vkd_policy/vkd_policy/paths.py"):
        text = path.read_text()
        assert '"push left"' not in text and '"CartPole Pixels"' not in text and '"acrobot": 5.0' not in text, path


def test_the_report_labels_and_orders_envs_through_envs_py():
    from vkd_train.learn import report

    rows = [{"env": e} for e in ("LunarLander-v3", "acrobot", TOY, "cartpole")]
    assert report._envs(rows) == ["cartpole", "acrobot", "LunarLander-v3", TOY]
    t3 = report.markdown_t3([{"env": e, "head": "d8", "params": 1, "reduction": 0.0, "train_min_median": 0.0,
                              "quantum_pct": None} for e in ("cartpole", "LunarLander-v3")])
    assert [line.split(" | ")[0] for line in t3.splitlines()[2:]] == ["| CartPole Pixels", "| LunarLander-v3"]


def test_vkd_demo_refuses_a_bad_teacher_before_it_makes_its_output_folder(tmp_path):
    (tmp_path / "empty.pt").write_bytes(b"")
    for teacher, message in ((tmp_path / "empty.pt", "not a readable torch checkpoint"),
                             (ROOT / "models/teachers/acrobot_seed0.pt", "3 actions, the environment has 2")):
        done = vkd("demo", "--teacher", teacher, "--out", tmp_path / "demo")
        assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr, done.stderr
        assert not (tmp_path / "demo").exists()


def test_resources_weighs_any_env_by_its_control_rate():
    pytest.importorskip("qiskit_aer")
    from vkd_policy import device

    r = device.resources("angle", envs=["cartpole", TOY])
    assert {env: c["hz"] for env, c in r["control"].items()} == {"cartpole": 50.0, TOY: 20.0}
    for c in r["control"].values():
        assert c["max_shots"] == int((1 / c["hz"]) // r["per_shot_s"])


# ----------------------------------------------------------------------------- the commands take any --env
def vkd(*args, home: Path | None = None, timeout=300):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH", "")) if p))
    if home is not None:
        env["VKD_HOME"] = str(home)
    return subprocess.run([VKD, *map(str, args)], capture_output=True, text=True, timeout=timeout, env=env)


def refused(done, *words):
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    lines = done.stderr.strip().splitlines()
    assert lines and "error:" in lines[0] and "fix:" in done.stderr, done.stderr
    for word in words:
        assert word in done.stderr, (word, done.stderr)


@pytest.fixture
def empty_home(tmp_path):
    """A checkout with no shipped models (VKD_HOME)."""
    home = tmp_path / "home"
    (home / "models" / "teachers").mkdir(parents=True)
    (home / "models" / "heads").mkdir()
    return home


def test_the_help_of_every_command_with_env_says_any_env():
    for cmd in (["video"], ["bench", "loop"], ["bench", "finetune"], ["demo"]):
        done = vkd(*cmd, "--help")
        assert done.returncode == 0, done.stderr
        assert "any gymnasium id" in " ".join(done.stdout.split()), (cmd, done.stdout)
        assert "{cartpole,acrobot}" not in done.stdout, cmd


def test_video_refuses_a_checkpoint_of_another_env_and_an_unknown_env(tmp_path):
    out = tmp_path / "v.mp4"
    done = vkd("video", "--env", TOY, "--policy", CARTPOLE_TEACHER, "--out", out)
    refused(done, "vkd/CartPolePixels-v0", TOY, "--env cartpole")
    done = vkd("video", "--env", "LunarLander-v3", "--policy", CARTPOLE_TEACHER, "--out", out)
    refused(done, "vkd/CartPolePixels-v0", "LunarLander-v3")
    refused(vkd("video", "--env", "Nope-v0", "--policy", CARTPOLE_TEACHER, "--out", out), "unknown env 'Nope-v0'")
    assert not out.exists()


def _toy_teacher(path: Path) -> Path:
    """A teacher for ToyReach with random weights (a video needs a policy for the env, not a good one)."""
    import torch

    from vkd_policy.encoder import NatureCNN
    from vkd_policy.heads import TeacherHead
    from vkd_policy.policy import save_teacher

    torch.manual_seed(0)
    return save_teacher(path, NatureCNN(), TeacherHead(2), TOY, {"test": True})


def test_video_of_a_gymnasium_task_is_its_own_render_at_its_own_fps(tmp_path):
    import cv2

    out = tmp_path / "toy.mp4"
    done = vkd("video", "--env", TOY, "--policy", _toy_teacher(tmp_path / "toy.pt"), "--out", out, "--max-steps", 5)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "at 20 fps" in done.stdout, done.stdout  # ToyReach's render_fps, not a builtin's 50
    cap = cv2.VideoCapture(str(out))
    try:
        frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = cap.get(cv2.CAP_PROP_FPS)
        ok, frame = cap.read()
    finally:
        cap.release()
    assert 1 <= frames <= 5 and fps == pytest.approx(20.0) and ok
    from vkd_train.learn import video

    # the toy's 64x64 render enlarged x7 (448, room for the 2x2 grid of the input) beside the input panel
    assert video.full_scale(64) == 7 and video.full_scale(400) == video.full_scale(500) == 1
    assert frame.shape[:2] == (448 + video.BAND_H, 448 + 448)
    toy = envs.GymPixelEnv(TOY, render_mode="rgb_array")
    toy.reset(seed=0)  # vkd video's episode 0 (--seed 0)
    first = video.upscale(toy.render(), 7)
    toy.close()
    grey = lambda rgb: rgb.astype(np.float64) @ [0.299, 0.587, 0.114]  # noqa: E731
    off = np.abs(grey(frame[:448, :448, ::-1]) - grey(first)) > 48  # BGR from OpenCV; mp4v is lossy
    assert off.sum() <= 10, off.sum()  # the env's own first render, enlarged, not another frame


def test_bench_loop_refuses_an_env_without_a_shipped_teacher_before_any_node(empty_home):
    missing = empty_home / "models" / "teachers" / "LunarLander-v3_seed0.pt"
    refused(vkd("bench", "loop", "--env", "LunarLander-v3", "--steps", 10, home=empty_home),
            str(missing), "vkd teacher --env LunarLander-v3")
    refused(vkd("bench", "loop", "--env", TOY, "--soak", 10, home=empty_home), "no shipped teacher for " + TOY)
    refused(vkd("bench", "loop", "--env", "Nope-v0", home=empty_home), "unknown env 'Nope-v0'")


def test_demo_refuses_an_env_without_a_shipped_teacher_before_any_work(empty_home, tmp_path):
    out = tmp_path / "demo"
    missing = empty_home / "models" / "teachers" / "LunarLander-v3_seed0.pt"
    refused(vkd("demo", "--env", "LunarLander-v3", "--out", out, home=empty_home), str(missing),
            "vkd teacher --env LunarLander-v3")
    refused(vkd("demo", "--env", TOY, "--teacher", tmp_path / "none.pt", "--out", out), "--teacher", "none.pt")
    refused(vkd("demo", "--env", "Nope-v0", "--out", out, home=empty_home), "unknown env 'Nope-v0'")
    assert not out.exists()


def test_bench_finetune_refuses_an_env_without_shipped_heads_before_any_run(empty_home):
    missing = empty_home / "models" / "heads" / "LunarLander-v3_seed0_angle.pt"
    refused(vkd("bench", "finetune", "--env", "LunarLander-v3", "--heads", "angle", home=empty_home), str(missing),
            "vkd distill", "--head angle")


def test_the_shipped_model_lookups_say_what_is_missing(empty_home, monkeypatch):
    from vkd_policy import paths

    monkeypatch.setenv("VKD_HOME", str(empty_home))
    with pytest.raises(VkdError, match="no shipped teacher for LunarLander-v3") as e:
        paths.shipped_teacher("LunarLander-v3")
    assert str(empty_home / "models" / "teachers" / "LunarLander-v3_seed0.pt") in e.value.fix
    with pytest.raises(VkdError, match="no shipped d8 head for LunarLander-v3"):
        paths.shipped_head("LunarLander-v3", "d8")
    monkeypatch.delenv("VKD_HOME")
    assert paths.shipped_teacher("cartpole") == ROOT / "models" / "teachers" / "cartpole_seed0.pt"
    assert paths.shipped_head("acrobot", "angle") == ROOT / "models" / "heads" / "acrobot_seed0_angle.pt"


def test_shipped_model_files_are_named_by_one_tag_whatever_the_env_is_called(monkeypatch, tmp_path):
    """A builtin named by its vkd id finds the same files as by its short name; a gymnasium id with ``/`` or
    ``:`` stays one file name in models/teachers (review: ``vkd bench loop --env vkd/CartPolePixels-v0``
    looked for models/teachers/vkd/CartPolePixels-v0_seed0.pt and told the user to train a teacher)."""
    from vkd_policy import paths

    monkeypatch.setenv("VKD_HOME", str(tmp_path))
    assert paths.default_teacher_path("vkd/CartPolePixels-v0") == paths.default_teacher_path("cartpole") \
        == tmp_path / "models/teachers/cartpole_seed0.pt"
    assert paths.default_head_path("vkd/AcrobotPixels-v0", "angle", 2) == tmp_path / "models/heads/acrobot_seed2_angle.pt"
    assert paths.default_teacher_path("LunarLander-v3", 4).name == "LunarLander-v3_seed4.pt"
    assert paths.default_teacher_path("ALE/Pong-v5").parent == tmp_path / "models/teachers"
    assert paths.default_head_path("toyenv:ToyReach-v0", "d8").name == "toyenv_ToyReach-v0_seed0_d8.pt"
    monkeypatch.delenv("VKD_HOME")
    assert paths.shipped_teacher("vkd/CartPolePixels-v0").is_file()  # the shipped one, found by its id


def test_an_env_without_a_time_limit_is_cut_at_no_limit_steps_everywhere_vkd_steps_it(tmp_path, monkeypatch):
    """Evaluation, trace and video stop an endless episode after NO_LIMIT_STEPS (review: vkd video ran forever)."""
    from vkd_policy import load_policy
    from vkd_train.learn import video
    from vkd_train.learn.evaluation import evaluate, trace

    monkeypatch.setattr(envs, "NO_LIMIT_STEPS", 7)
    forever = "vkdtest/ToyForever-v0"
    teacher = _toy_teacher(tmp_path / "toy.pt")
    policy = load_policy(teacher)
    assert evaluate(policy.act, forever, episodes=2, seed=0)["lengths"] == [7, 7]
    assert [s["t"] for s in trace(policy, forever, 1)] == list(range(7))
    wrote = video.policy_video(policy, forever, 1, tmp_path / "forever.avi")
    assert [s["t"] for s in wrote["steps"]] == list(range(7)), wrote.get("steps", wrote)


@pytest.mark.parametrize("env_id,message", [
    (":Foo-v0", "is not 'module:Name-v0'"), (":", "is not 'module:Name-v0'"), (".x:Foo-v0", "is not 'module:Name-v0'"),
    ("vkdtest_badmod:Foo-v0", "importing module 'vkdtest_badmod' failed (RuntimeError: boom at import)"),
    ("vkdtest_exitmod:Foo-v0", "importing module 'vkdtest_exitmod' failed (SystemExit: 3)"),
])
def test_a_module_prefix_that_cannot_register_anything_is_a_clear_error(env_id, message, tmp_path, monkeypatch):
    (tmp_path / "vkdtest_badmod.py").write_text('raise RuntimeError("boom at import")\n')
    (tmp_path / "vkdtest_exitmod.py").write_text("import sys\nsys.exit(3)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(VkdError) as refused:
        envs.spec(env_id)
    assert message in str(refused.value)


@pytest.mark.parametrize("env_id,message", [("vkdtest/ToyStrip-v0", "renders 600x2 frames"),
                                            ("vkdtest/ToyFast-v0", r"render_fps 1e\+09 is not a frame rate")])
def test_vkd_video_names_the_env_when_its_render_cannot_be_drawn(env_id, message, tmp_path):
    from vkd_policy import load_policy
    from vkd_train.learn import video

    policy = load_policy(_toy_teacher(tmp_path / "toy.pt"))
    with pytest.raises(VkdError, match=message):
        video.policy_video(policy, env_id, 1, tmp_path / "v.avi", max_steps=2)


def test_bench_render_of_a_gymnasium_id_measures_the_three_ways_of_stepping_it():
    done = vkd("bench", "render", "--env", TOY, "--frames", "60", "--json")
    assert done.returncode == 0, done.stderr
    r = json.loads(done.stdout)
    assert r["env"] == TOY and r["steps"] == 60 and r["render_size"] == [64, 64]  # the toy's own 64x64 render
    assert all(r[k] > 0 for k in ("step_per_s", "step_render_per_s", "step_contract_per_s"))
    assert r["render_share"] == pytest.approx(1 - r["step_contract_per_s"] / r["step_per_s"])
    refused(vkd("bench", "render", "--env", "Pendulum-v1"), "Discrete(n)")
