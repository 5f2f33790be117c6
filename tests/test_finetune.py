"""``vkd finetune``: PPO from a distilled warm start (vkd_train.learn.finetune).

What is checked, each able to fail:
* GAE equals stable-baselines3's own ``RolloutBuffer.compute_returns_and_advantage`` on the same rollout;
* the frozen encoder runs once per rollout sample (a hook on its convolutions counts the rows), never
  again in PPO's epochs;
* the same seed gives the same weights and curve; a run resumed after its first chunk gives exactly the
  uninterrupted run's weights, curve and training returns;
* a wrong env, a teacher whose encoder is not the head's, a work folder of another configuration and
  both/neither of --student/--random-head are refused before any step (exit 2, no traceback);
* PPO improves a randomly initialised head (the return rises on the fixed evaluation episodes);
* over a real head_node, a checkpoint fine-tuned with ``--unfreeze-last`` (its own encoder) answers
  every frame with the fine-tuned policy's logits, which are not the warm start's.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vkd_env.errors import VkdError
from vkd_policy import load_policy, paths
from vkd_train.learn import finetune as ft

ROOT = Path(__file__).resolve().parents[1]
VKD = [sys.executable, "-m", "vkd_train.cli"]
ROS2 = str(Path(sys.executable).parent / "ros2")
SMALL = {"n_envs": 4, "n_steps": 32, "chunk": 2, "epochs": 2, "minibatch": 64, "eval_episodes": 2, "final_episodes": 2,
         "critic_warmup": 1}


def _cfg(tmp: Path, env: str = "acrobot", head: str = "angle", steps: int = 512, **kw) -> dict:
    cfg = {**ft.DEFAULTS, **SMALL, "env": env, "seed": 3, "steps": steps, "student": str(paths.default_head_path(env, head)),
           "random_head": None, "teacher": None, "out": str(tmp)}
    cfg.update(kw)
    return cfg


def _weights(out: Path) -> dict:
    return torch.load(out / "final.pt", weights_only=True)["head"]


def test_gae_equals_stable_baselines3s_rollout_buffer():
    from gymnasium import spaces
    from stable_baselines3.common.buffers import RolloutBuffer

    rng = np.random.default_rng(0)
    T, N = 9, 3
    reward = rng.normal(size=(T, N)).astype(np.float32)
    value = rng.normal(size=(T, N)).astype(np.float32)
    done = (rng.random((T, N)) < 0.25).astype(np.float32)  # done[t]: the episode ended after step t
    last = rng.normal(size=N).astype(np.float32)
    buf = RolloutBuffer(T, spaces.Box(-1, 1, (1,)), spaces.Discrete(2), n_envs=N, gamma=0.97, gae_lambda=0.9)
    for t in range(T):
        start = np.ones(N, dtype=np.float32) if t == 0 else done[t - 1]
        buf.add(np.zeros((N, 1), np.float32), np.zeros((N, 1)), reward[t], start, torch.as_tensor(value[t]),
                torch.zeros(N))
    buf.compute_returns_and_advantage(torch.as_tensor(last), done[-1])
    adv, ret = ft.gae(*map(torch.as_tensor, (reward, value, done, last)), 0.97, 0.9)
    np.testing.assert_allclose(adv.numpy(), buf.advantages, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret.numpy(), buf.returns, rtol=1e-5, atol=1e-5)


def test_the_frozen_encoder_runs_once_per_rollout_sample(tmp_path, monkeypatch):
    rows = []
    real = ft.load_student

    def counted(cfg):
        policy, source = real(cfg)
        policy.encoder.cnn.register_forward_hook(lambda module, inputs, output: rows.append(len(output)))
        return policy, source

    monkeypatch.setattr(ft, "load_student", counted)
    # evaluation encodes its own episodes: leave it out of the count (its return is not checked here)
    monkeypatch.setattr(ft, "evaluate", lambda *a, **k: {"mean": 0.0, "std": 0.0, "returns": []})
    # CartPole's shipped head keeps the pole up far longer than 32 steps: no time-limit truncation,
    # whose last observation would be encoded once more for its value
    cfg = _cfg(tmp_path, env="cartpole", head="d8", steps=4 * 32 * 2 * 2, epochs=4)
    r = ft.finetune(cfg, progress=False)
    chunks, n, T, U = 2, cfg["n_envs"], cfg["n_steps"], cfg["chunk"]
    assert r["env_steps"] == chunks * U * n * T
    # per chunk: the first observations of every slot, then each step's next observations
    assert sum(rows) == chunks * (n + U * n * T), f"{sum(rows)} encoder rows for {r['env_steps']} samples"


def test_same_seed_same_numbers_and_a_resumed_run_equals_an_uninterrupted_one(tmp_path):
    a = ft.finetune(_cfg(tmp_path / "a"), progress=False)
    b = ft.finetune(_cfg(tmp_path / "b"), progress=False)
    assert a["curve"] == b["curve"] and a["train_returns"] == b["train_returns"]
    for k, v in _weights(tmp_path / "a").items():
        assert torch.equal(v, _weights(tmp_path / "b")[k]), k
    start = load_policy(paths.default_head_path("acrobot", "angle"), teacher=paths.default_teacher_path("acrobot"))
    assert any(not torch.equal(v, start.head.state_dict()[k]) for k, v in _weights(tmp_path / "a").items()), \
        "PPO changed nothing"
    # interrupted after its first chunk: the second chunk's state and the result never written
    work = tmp_path / "b" / "work"
    (work / "chunk2.pt").unlink()
    (tmp_path / "b" / "result.json").unlink()
    (tmp_path / "b" / "final.pt").unlink()
    c = ft.finetune(_cfg(tmp_path / "b"), progress=False)
    assert c["resumed_from_chunk"] == 1 and a["resumed_from_chunk"] == 0  # it did continue from the saved chunk
    assert c["curve"] == a["curve"] and c["train_returns"] == a["train_returns"] and c["stats"] == a["stats"]
    for k, v in _weights(tmp_path / "a").items():
        assert torch.equal(v, _weights(tmp_path / "b")[k]), k
    # another seed is another run
    d = ft.finetune(_cfg(tmp_path / "d", seed=4), progress=False)
    assert d["train_returns"] != a["train_returns"]


def test_bad_starts_are_refused_before_any_step(tmp_path):
    def vkd(*args):
        return subprocess.run([*VKD, "finetune", *args], capture_output=True, text=True, timeout=120)

    head = str(paths.default_head_path("acrobot", "angle"))
    cases = [
        (["--student", head, "--env", "cartpole"], "is for vkd/AcrobotPixels-v0, not vkd/CartPolePixels-v0"),
        (["--student", head, "--env", "acrobot", "--teacher", "models/teachers/acrobot_seed1.pt"], "encoder mismatch"),
        (["--student", head, "--random-head", "d8", "--env", "acrobot"], "exactly one of --student"),
        (["--env", "acrobot"], "exactly one of --student"),
        (["--random-head", "d8", "--env", "acrobot"], "--random-head needs --teacher"),
        (["--student", "models/teachers/acrobot_seed0.pt", "--env", "acrobot"], "is a teacher checkpoint"),
    ]
    for args, message in cases:
        out = tmp_path / "refused"
        done = vkd(*args, "--steps", "64", "--out", str(out))
        assert done.returncode == 2, done.stderr
        assert message in done.stderr and "Traceback" not in done.stderr, done.stderr
        assert not (out / "work" / "chunk1.pt").exists()
    # a work folder of another configuration
    ft.finetune(_cfg(tmp_path / "w", steps=256), progress=False)
    with pytest.raises(VkdError, match="another configuration .*lr"):
        ft.finetune(_cfg(tmp_path / "w", steps=256, lr=1e-3), progress=False)
    with pytest.raises(VkdError, match="another configuration .*student_sha256"):
        ft.finetune(_cfg(tmp_path / "w", steps=256, student=str(paths.default_head_path("acrobot", "d8")), head="d8"),
                    progress=False)


@pytest.mark.slow
def test_ppo_improves_a_random_head(tmp_path):
    cfg = {**ft.DEFAULTS, "env": "cartpole", "seed": 0, "steps": 12_000, "student": None, "random_head": "d8",
           "teacher": str(paths.default_teacher_path("cartpole")), "out": str(tmp_path), "eval_episodes": 10,
           "final_episodes": 10, "chunk": 3}
    r = ft.finetune(cfg, progress=False)
    start, last = r["curve"][0]["mean"], max(e["mean"] for e in r["curve"][1:])
    assert last > start + 50, r["curve"]


@pytest.mark.ros
@pytest.mark.slow
def test_head_node_serves_a_checkpoint_finetuned_with_its_last_encoder_layer(procs, tmp_path):
    from test_head_node import HeadClient
    from test_head_readout import _frames

    out = tmp_path / "tuned"
    ft.finetune(_cfg(out, env="cartpole", head="angle", steps=512, unfreeze_last=True, lr=3e-3), progress=False)
    tuned = load_policy(out / "final.pt", teacher=paths.default_teacher_path("cartpole"))
    start = load_policy(paths.default_head_path("cartpole", "angle"), teacher=paths.default_teacher_path("cartpole"))
    assert tuned.metadata["encoder_sha256"] != start.metadata["encoder_sha256"]
    assert json.loads(json.dumps(tuned.metadata))["teacher_encoder_sha256"] == start.metadata["encoder_sha256"]
    frames = _frames(12)
    assert not np.allclose(tuned.logits(np.stack(frames)), start.logits(np.stack(frames)), atol=1e-4)
    procs.start([ROS2, "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=angle",
                 "-p", f"head_checkpoint:={out / 'final.pt'}"])
    client = HeadClient()
    try:
        for k, obs in enumerate(frames):
            a = client.ask(obs, 1000 + k, timeout=60 if k == 0 else 20)
            want = tuned.logits(obs[None])[0]
            np.testing.assert_allclose(a.axes, want, rtol=0, atol=1e-5, err_msg=f"frame {k}")
            assert list(a.buttons) == [int(np.argmax(want))]
    finally:
        client.close()


def test_the_warmstart_grid_runs_resumes_refuses_a_missing_student_and_reports_curves(tmp_path):
    import yaml

    cfg = {"envs": ["acrobot"], "teacher_seeds": [0], "heads": ["angle", "d8"], "starts": [1000, "random"],
           "replicas": [0], "students": str(ROOT / "models/heads/{env}_seed{teacher_seed}_{head}.pt"),
           "teachers": str(ROOT / "models/teachers/{env}_seed{teacher_seed}.pt"), "steps": {"acrobot": 256},
           "finetune": SMALL, "out": str(tmp_path / "ws")}
    conf = tmp_path / "ws.yaml"
    conf.write_text(yaml.safe_dump(cfg))
    vkd = [*VKD, "warmstart", str(conf), "--jobs", "2"]
    done = subprocess.run(vkd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    results = sorted((tmp_path / "ws").rglob("result.json"))
    assert len(results) == 4
    rand = json.loads((tmp_path / "ws/acrobot/teacher0/angle/startrandom/rep0/result.json").read_text())
    warm = json.loads((tmp_path / "ws/acrobot/teacher0/angle/start1000/rep0/result.json").read_text())
    assert rand["student"]["path"] is None and warm["student"]["path"].endswith("acrobot_seed0_angle.pt")
    assert warm["curve"][0]["mean"] > rand["curve"][0]["mean"]  # the distilled start is the better one
    again = subprocess.run(vkd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "4 done, 0 to run" in again.stdout, again.stdout
    rep = subprocess.run([*VKD, "report", str(tmp_path / "ws"), "--out", str(tmp_path / "rep")], capture_output=True,
                         text=True, timeout=300)
    assert rep.returncode == 0, rep.stderr
    md = (tmp_path / "rep/finetune.md").read_text()
    assert md.count("| Acrobot Pixels |") == 4 and "KD 1k student" in md and "random head" in md
    assert (tmp_path / "rep/finetune.png").stat().st_size > 10_000
    # a start whose student does not exist: refused before any run, nothing written
    cfg["starts"] = [1000]
    cfg["students"] = str(tmp_path / "nowhere/{head}_{budget}.pt")
    cfg["out"] = str(tmp_path / "ws2")
    conf.write_text(yaml.safe_dump(cfg))
    bad = subprocess.run(vkd, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "does not exist" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr
    assert not (tmp_path / "ws2").exists()


def test_steps_may_grow_on_a_resume_and_give_the_longer_run_a_damaged_chunk_is_refused(tmp_path):
    long = ft.finetune(_cfg(tmp_path / "long", steps=512), progress=False)
    ft.finetune(_cfg(tmp_path / "grown", steps=256), progress=False)  # one chunk, then asked for two
    grown = ft.finetune(_cfg(tmp_path / "grown", steps=512), progress=False)
    assert grown["resumed_from_chunk"] == 1 and grown["curve"] == long["curve"] and grown["stats"] == long["stats"]
    assert (tmp_path / "long/best.pt").is_file()  # written at the start, so there always is one
    with pytest.raises(VkdError, match="more than --steps"):
        ft.finetune(_cfg(tmp_path / "grown", steps=256), progress=False)
    chunk = tmp_path / "grown/work/chunk2.pt"
    chunk.write_bytes(chunk.read_bytes()[:1000])
    with pytest.raises(VkdError, match="chunk2.pt is damaged"):
        ft.finetune(_cfg(tmp_path / "grown", steps=512), progress=False)
    (tmp_path / "grown/work/config.json").write_text("{not json")
    with pytest.raises(VkdError, match="not valid JSON"):
        ft.finetune(_cfg(tmp_path / "grown", steps=512), progress=False)


def test_a_random_head_follows_the_seed(tmp_path):
    def start(out, seed):
        cfg = {**_cfg(out, steps=256, seed=seed), "student": None, "random_head": "angle",
               "teacher": str(paths.default_teacher_path("acrobot"))}
        return ft.finetune(cfg, progress=False)

    torch.manual_seed(123)  # the process's random state before the run must not matter
    a = start(tmp_path / "a", 5)
    torch.rand(7)
    b = start(tmp_path / "b", 5)
    c = start(tmp_path / "c", 6)
    wa, wb, wc = (torch.load(tmp_path / x / "best.pt", weights_only=True)["head"] for x in "abc")
    assert all(torch.equal(wa[k], wb[k]) for k in wa) and a["curve"] == b["curve"]
    assert not torch.equal(wa["weights"], wc["weights"])


def test_a_self_contained_checkpoint_fine_tuned_again_loads_and_a_wrong_teacher_is_refused(tmp_path):
    ft.finetune(_cfg(tmp_path / "u", env="cartpole", head="d8", steps=256, unfreeze_last=True), progress=False)
    again = _cfg(tmp_path / "v", env="cartpole", head="d8", steps=256, student=str(tmp_path / "u/final.pt"))
    ft.finetune(again, progress=False)
    tuned = load_policy(tmp_path / "v/final.pt")  # it carries the encoder it was trained on
    assert tuned.metadata["encoder_sha256"] == load_policy(tmp_path / "u/final.pt").metadata["encoder_sha256"]
    assert tuned.metadata["teacher_encoder_sha256"] == load_policy(paths.default_teacher_path("cartpole")).metadata["encoder_sha256"]
    with pytest.raises(VkdError, match="encoder mismatch"):
        load_policy(tmp_path / "u/final.pt", teacher=paths.default_teacher_path("acrobot"))
