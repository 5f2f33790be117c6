"""Teachers: a resumed DAgger bootstrap equals an uninterrupted one; shipped teachers evaluate deterministically."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vkd_train.learn.teacher import Log, bootstrap

ROOT = Path(__file__).resolve().parents[1]
VKD = str(Path(sys.executable).parent / "vkd")


def _untrained_state_teacher():
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    return PPO("MlpPolicy", make_vec_env("CartPole-v1", n_envs=1, seed=0), seed=0, device="cpu", n_steps=32, batch_size=32)


def _round_state(work: Path, r: int) -> dict:
    return torch.load(work / f"dagger_round{r:02d}.pt", weights_only=True)


def test_a_resumed_bootstrap_continues_on_the_whole_aggregate_as_if_never_stopped(tmp_path):
    teacher = _untrained_state_teacher()
    whole = tmp_path / "whole"
    bootstrap("cartpole", 3, teacher, whole, Log(whole / "log.jsonl"), rounds=2, updates=4)
    parts = tmp_path / "parts"
    bootstrap("cartpole", 3, teacher, parts, Log(parts / "log.jsonl"), rounds=1, updates=4)  # "stopped" after round 0
    assert not (parts / "dagger_round01.pt").exists()
    bootstrap("cartpole", 3, teacher, parts, Log(parts / "log.jsonl"), rounds=2, updates=4)  # resumed
    a, b = _round_state(whole, 1), _round_state(parts, 1)
    for key in a["student"]:
        torch.testing.assert_close(a["student"][key], b["student"][key], rtol=0, atol=0)
    assert a["rng"] == b["rng"]
    resumed = [json.loads(line) for line in open(parts / "log.jsonl") if '"resumed"' in line]
    with np.load(parts / "dagger_data00.npz") as round0:
        assert resumed[-1]["aggregate_frames"] == len(round0["obs"]) > 0


def test_a_state_teacher_trained_with_vecnormalize_labels_raw_states_as_its_policy_sees_them():
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from vkd_train.learn.teacher import StateTeacher, quiet_logger, state_logits

    venv = VecNormalize(make_vec_env("Acrobot-v1", n_envs=2, seed=0), norm_obs=True, norm_reward=True, clip_obs=2.0)
    model = PPO("MlpPolicy", venv, seed=0, device="cpu", n_steps=64, batch_size=64, n_epochs=1)
    model.set_logger(quiet_logger())  # no /tmp/SB3-<date> folder
    model.learn(256)  # statistics away from (0, 1), clipping active
    states = np.random.default_rng(0).normal(0, 3, size=(50, 6))
    norm = {"mean": venv.obs_rms.mean, "var": venv.obs_rms.var, "epsilon": np.asarray(venv.epsilon),
            "clip": np.asarray(venv.clip_obs)}
    seen = torch.as_tensor(venv.normalize_obs(states), dtype=torch.float32)  # what the policy saw in training
    with torch.no_grad():
        want = model.policy.get_distribution(seen).distribution.logits.numpy()
    np.testing.assert_allclose(StateTeacher(model, norm).logits(states), want, rtol=1e-5, atol=1e-6)
    raw = state_logits(model, states)  # a bare model: no normalisation
    assert np.abs(raw - want).max() > 1e-3


def test_vkd_evaluate_a_shipped_teacher_is_deterministic_and_reports_every_episode():
    cmd = [VKD, "evaluate", "--policy", str(ROOT / "models/teachers/cartpole_seed1.pt"), "--env", "cartpole",
           "--episodes", "3", "--seed", "5", "--json"]
    runs = [subprocess.run(cmd, capture_output=True, text=True, timeout=300) for _ in range(2)]
    for done in runs:
        assert done.returncode == 0, done.stderr
    first, second = (json.loads(done.stdout) for done in runs)
    for result in (first, second):
        for timing in ("wall_s", "steps_per_s"):  # timings: the only fields allowed to differ
            result.pop(timing)
    assert first == second
    assert len(first["returns"]) == len(first["lengths"]) == 3
    assert first["mean"] > 200  # a solved teacher, far above a random policy (~22)


@pytest.mark.slow
def test_the_direct_route_trains_from_pixels_on_both_envs_and_exports_loadable_teachers(tmp_path):
    from vkd_policy import load_policy

    out = tmp_path / "direct.pt"
    acrobot = subprocess.run([VKD, "teacher", "--env", "acrobot", "--route", "direct", "--direct-steps", "1024",
                              "--seed", "0", "--out", str(tmp_path / "acrobot.pt"), "--threads", "1", "--preprocess", "scale",
                              "--eval-episodes", "5"],
                             capture_output=True, text=True, timeout=600)
    assert acrobot.returncode == 0, acrobot.stdout[-2000:] + acrobot.stderr[-2000:]
    plain = load_policy(tmp_path / "acrobot.pt")
    assert plain.logits(np.zeros((1, 4, 84, 84), np.uint8)).shape == (1, 3)
    # --preprocess travels with the checkpoint (its contract's value too); a resume with another is refused
    assert plain.metadata["preprocess"] == "scale" == plain.encoder.preprocess == plain.contract.value
    assert plain.metadata["config"]["eval_episodes"] == 5  # --eval-episodes: the final evaluation's size, in the checkpoint
    final = [json.loads(line) for line in open(tmp_path / "acrobot.pt.work/log.jsonl") if '"done"' in line][-1]
    assert final["eval_mean"] == round(plain.metadata["config"]["eval_mean"], 2)
    other = subprocess.run([VKD, "teacher", "--env", "acrobot", "--route", "direct", "--direct-steps", "1024", "--seed", "0",
                            "--out", str(tmp_path / "acrobot.pt"), "--force"], capture_output=True, text=True, timeout=120)
    assert other.returncode == 2 and "another configuration" in other.stderr, other.stderr
    done = subprocess.run([VKD, "teacher", "--env", "cartpole", "--route", "direct", "--direct-steps", "1024",
                           "--seed", "0", "--out", str(out), "--threads", "1", "--eval-episodes", "5"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    events = [json.loads(line) for line in open(str(out) + ".work/log.jsonl")]
    assert [e["env_steps"] for e in events if e["event"] == "direct"] == [1024]  # the pixel PPO ran
    saved = list(Path(str(out) + ".work").glob("direct_ppo_*.zip"))
    assert len(saved) == 1  # its resumable checkpoint
    policy = load_policy(out)
    assert policy.metadata["preprocess"] == "invert_diff"  # the default
    obs = np.zeros((3, 4, 84, 84), dtype=np.uint8)
    assert policy.logits(obs).shape == (3, 2) and policy.metadata["env_id"] == "vkd/CartPolePixels-v0"
    again = subprocess.run([VKD, "teacher", "--env", "cartpole", "--route", "direct", "--out", str(out)],
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "already exists" in again.stderr and "Traceback" not in again.stderr
    # a longer run resumes from the saved PPO model instead of starting over
    longer = subprocess.run([VKD, "teacher", "--env", "cartpole", "--route", "direct", "--direct-steps", "2048",
                             "--seed", "0", "--out", str(out), "--threads", "1", "--force", "--eval-episodes", "5"],
                            capture_output=True, text=True, timeout=600)
    assert longer.returncode == 0, longer.stdout[-2000:] + longer.stderr[-2000:]
    events = [json.loads(line) for line in open(str(out) + ".work/log.jsonl")]
    assert any(e["event"] == "direct" and e.get("status") == "resumed" and e["env_steps_done"] == 1024 for e in events)
    assert [e["env_steps"] for e in events if e["event"] == "direct" and "env_steps" in e] == [1024, 2048]


def _tiny_acrobot_ppo(monkeypatch, steps: int) -> None:
    from vkd_train.learn import teacher as t

    monkeypatch.setitem(t.STATE_PPO, "acrobot", dict(n_envs=2, steps=steps, normalize=True,
                                                      kwargs=dict(n_steps=64, batch_size=64, n_epochs=1, gamma=0.99)))
    monkeypatch.setattr(t, "STATE_SAVE_EVERY", 128)


def test_an_interrupted_state_ppo_continues_from_its_last_save_with_its_vecnormalize(tmp_path, monkeypatch):
    """The state PPO saves itself (and its VecNormalize statistics) every STATE_SAVE_EVERY steps; a rerun
    after an interruption loads that save and trains only the steps still to come."""
    from stable_baselines3 import PPO

    from vkd_train.learn import teacher as t

    _tiny_acrobot_ppo(monkeypatch, 256)
    work = tmp_path / "work"
    sb3_dirs = tmp_path / "sb3tmp"
    sb3_dirs.mkdir()
    monkeypatch.setattr("tempfile.tempdir", str(sb3_dirs))  # where SB3's default logger would make SB3-<date>
    first = t.state_teacher("acrobot", 0, work, Log(work / "log.jsonl"))
    assert [p.name for p in sb3_dirs.glob("SB3-*")] == []  # vkd's quiet logger: no SB3-<date> folder left behind
    marker = json.loads((work / "state_teacher.partial.json").read_text())
    assert marker["num_timesteps"] == 256 and marker["vecnormalize"]["obs_count"] > 256
    (work / "state_teacher.zip").unlink()  # as if stopped after the last periodic save
    monkeypatch.setitem(t.STATE_PPO, "acrobot", {**t.STATE_PPO["acrobot"], "steps": 512})
    again = t.state_teacher("acrobot", 0, work, Log(work / "log.jsonl"))
    events = [json.loads(line) for line in open(work / "log.jsonl")]
    resumed = [e for e in events if e.get("status") == "resumed"]
    assert resumed and resumed[-1]["env_steps_done"] == 256, events
    assert events[-1]["env_steps_resumed_from"] == 256 and events[-1]["wall_s"] >= marker["wall_s"]
    assert PPO.load(work / "state_teacher.zip", device="cpu").num_timesteps == 512
    # the statistics went on from the saved ones: their count is the whole run's (a fresh VecNormalize: ~258)
    rms = again.model.get_env().obs_rms
    assert rms.count > 500, rms.count
    # and the resumed steps are new episodes (not a replay of the first ones: that leaves the mean unmoved)
    assert not np.allclose(first.obs_norm["mean"], again.obs_norm["mean"])
    saved = json.loads((work / "state_teacher_obs_norm.json").read_text())
    np.testing.assert_allclose(saved["mean"], again.obs_norm["mean"])


def test_a_damaged_or_cut_state_ppo_save_is_refused_or_started_over(tmp_path, monkeypatch):
    from vkd_env.errors import VkdError
    from vkd_train.learn import teacher as t

    _tiny_acrobot_ppo(monkeypatch, 256)
    work = tmp_path / "work"
    t.state_teacher("acrobot", 0, work, Log(work / "log.jsonl"))
    (work / "state_teacher.zip").unlink()
    good = (work / "state_teacher.partial.zip").read_bytes()
    (work / "state_teacher.partial.zip").write_bytes(good[: len(good) // 2])  # a truncated zip
    with pytest.raises(VkdError, match="damaged") as refused:
        t.state_teacher("acrobot", 0, work, Log(work / "log.jsonl"))
    assert "remove" in refused.value.fix
    (work / "state_teacher.partial.zip").write_bytes(good)
    marker = json.loads((work / "state_teacher.partial.json").read_text())
    (work / "state_teacher.partial.json").write_text(json.dumps({**marker, "num_timesteps": 128}))  # cut between files
    t.state_teacher("acrobot", 0, work, Log(work / "log.jsonl"))
    events = [json.loads(line) for line in open(work / "log.jsonl")]
    assert events[-2]["status"] == "warning" and "starts over" in events[-2]["message"]
    assert events[-1]["env_steps_resumed_from"] == 0
