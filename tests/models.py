"""Test policies whose action depends on the frame, laid out like a vkd checkout's models/ (for VKD_HOME).

A policy that plays one action whatever it sees makes every equivalence test pass for corrupted,
transposed or stale frames. So the test teacher is a shipped teacher (a trained encoder that sees
the pole or the links), and each test head is fitted to it on frames of its own env:

* CartPole: the shipped teacher as it is (it pushes left and right about half the time each).
* Acrobot: the shipped teacher plays "no torque" (action 1) on ~1 % of frames, so its action-1 logit
  gets a bias that makes action 1 win where the teacher is least sure (about a third of the frames).
  The result plays worse than the teacher but every action matters.
* Heads: fitted in-process to that teacher's logits (a few hundred Adam steps on the frozen features
  of ~2000 frames the teacher saw), cached in the process and on disk (:func:`_cached`), so a pytest
  run fits each once, also with several workers (pytest-xdist).

``tests/test_models.py`` checks that every one of them picks every action on a real share of its
own evaluation frames, and that the heads agree with their teacher.
"""
from __future__ import annotations

import fcntl
import hashlib
import io
import os
import shutil
from functools import lru_cache, wraps
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vkd_policy.encoder import state_sha256
from vkd_policy.heads import make_head
from vkd_policy.policy import load_policy, save_head, save_teacher

ROOT = Path(__file__).resolve().parents[1]
ENV_IDS = {"cartpole": "vkd/CartPolePixels-v0", "acrobot": "vkd/AcrobotPixels-v0"}
N_ACTIONS = {"cartpole": 2, "acrobot": 3}
FIT_FRAMES, FIT_STEPS = 2048, 400
ACROBOT_ACTION1_SHARE = 0.3


def shipped_teacher(env: str, seed: int) -> Path:
    return ROOT / "models" / "teachers" / f"{env}_seed{seed % 5}.pt"


@lru_cache(maxsize=None)
def _inputs_key() -> str:
    """A digest of everything a test model is made from: this file, the code of vkd_env and vkd_policy
    (renderers, encoder, heads, simulators), the shipped teachers and the versions of the libraries that
    run them (torch, numpy, gymnasium's dynamics, OpenCV's resize, pygame)."""
    import cv2
    import gymnasium
    import pygame

    versions = (torch.__version__, np.__version__, gymnasium.__version__, cv2.__version__, pygame.version.ver)
    digest = hashlib.sha256(" ".join(versions).encode())
    src = ROOT / "ros2_ws" / "src"
    files = [Path(__file__), *sorted((ROOT / "models" / "teachers").glob("*.pt"))]
    for package in ("vkd_env/vkd_env", "vkd_policy/vkd_policy"):
        files += sorted(p for p in (src / package).rglob("*") if p.suffix in (".py", ".c"))
    for path in files:
        digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()[:20]


#: On-disk cache of the fitted models: inside this checkout (ignored by git), one folder per key.
CACHE = ROOT / ".pytest_cache" / "vkd-test-models"


@lru_cache(maxsize=None)
def _cache_folder() -> Path | None:
    """This key's folder (made; other keys' folders untouched for an hour removed, so a worker of a run
    whose code was edited mid-run never deletes a folder in use), or None where the checkout is not writable."""
    import time

    folder = CACHE / _inputs_key()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        for old in CACHE.iterdir():
            if old.is_dir() and old.name != folder.name and time.time() - old.stat().st_mtime > 3600:
                shutil.rmtree(old, ignore_errors=True)
    except OSError:
        return None
    return folder


def _cached(make):
    """``make(*args) -> bytes`` kept in this process and on disk under a key of its inputs
    (:func:`_inputs_key`), so the workers of one run, and later runs of the same code, fit each model
    once; a lock makes a second worker wait for the first one's result instead of fitting it again.
    Writes are atomic (a rename), so a killed run leaves no half file; no writable checkout, no disk cache."""
    @lru_cache(maxsize=None)
    @wraps(make)
    def cached(*args) -> bytes:
        folder = _cache_folder()
        if folder is None:
            return make(*args)
        name = hashlib.sha256(repr((make.__name__, args)).encode()).hexdigest()[:24]
        path = folder / f"{name}.pt"
        with open(folder / f"{name}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if path.is_file():
                return path.read_bytes()
            data = make(*args)
            tmp = folder / f"{name}.{os.getpid()}.tmp"
            tmp.write_bytes(data)
            os.replace(tmp, path)
            return data
    return cached


def _frames(policy, env: str, n: int, seed: int, epsilon: float = 0.2) -> np.ndarray:
    """``n`` observations from episodes driven by ``policy`` with epsilon-random actions."""
    from vkd_env.vector import PixelBatch

    rng = np.random.default_rng(seed)
    batch = PixelBatch(env, 16)
    batch.reset(range(16), [seed * 1000 + k for k in range(16)])
    episode = 16
    out = []
    while sum(len(o) for o in out) < n:
        obs = batch.obs.copy()
        out.append(obs)
        actions = policy.act(obs)
        random = rng.random(16) < epsilon
        actions[random] = rng.integers(0, N_ACTIONS[env], random.sum())
        _, _, term, trunc = batch.step(list(range(16)), actions)
        for k in np.flatnonzero(term | trunc):
            batch.reset([int(k)], [seed * 1000 + episode])
            episode += 1
    return np.concatenate(out)[:n]


@_cached
def _teacher_bytes(env: str, seed: int) -> bytes:
    """The test teacher of ``env``: a shipped teacher, for Acrobot with action 1 made common."""
    torch.manual_seed(seed)
    policy = load_policy(shipped_teacher(env, seed))
    if env == "acrobot":
        obs = _frames(policy, env, 1024, seed + 17)
        z = policy.logits(obs)
        # bias action 1 by the quantile of its gap to the best logit that makes it win on ~30 % of frames
        gap = z.max(axis=1) - z[:, 1]
        with torch.no_grad():
            policy.head.action_net.bias[1] += float(np.quantile(gap, ACROBOT_ACTION1_SHARE))
    buf = io.BytesIO()
    torch.save({"encoder": policy.encoder.state_dict(), "head": policy.head.state_dict(),
                "preprocess": policy.encoder.preprocess}, buf)
    return buf.getvalue()


def teacher_modules(env: str, seed: int = 0):
    """(encoder, teacher head) of the test teacher (fresh modules each call)."""
    from vkd_policy.encoder import NatureCNN
    from vkd_policy.heads import TeacherHead

    state = torch.load(io.BytesIO(_teacher_bytes(env, seed)), weights_only=True)
    encoder = NatureCNN(preprocess=state["preprocess"])
    encoder.load_state_dict(state["encoder"])
    head = TeacherHead(N_ACTIONS[env])
    head.load_state_dict(state["head"])
    return encoder.eval(), head.eval()


@_cached
def _head_bytes(env: str, name: str, seed: int) -> bytes:
    """A ``name`` head fitted to the test teacher's logits on its frozen features."""
    from vkd_policy.policy import Policy

    encoder, teacher_head = teacher_modules(env, seed)
    teacher = Policy(encoder, teacher_head, {"n_actions": N_ACTIONS[env]})
    obs = _frames(teacher, env, FIT_FRAMES, seed + 29)
    with torch.no_grad():
        features = teacher.features(obs)
        target = teacher_head(features)
    torch.manual_seed(seed)
    head = make_head(name, N_ACTIONS[env])
    opt = torch.optim.Adam(head.parameters(), lr=1e-2 if name in ("angle", "amplitude") else 3e-3)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(FIT_STEPS):
        idx = torch.randint(0, len(features), (256,), generator=gen)
        out = head(features[idx])
        loss = F.kl_div(F.log_softmax(out, 1), F.log_softmax(target[idx], 1), log_target=True, reduction="batchmean")
        loss = loss + F.cross_entropy(out, target[idx].argmax(1))
        opt.zero_grad()
        loss.backward()
        opt.step()
    buf = io.BytesIO()
    torch.save(head.state_dict(), buf)
    return buf.getvalue()


def make_models(home: Path, env: str = "cartpole", heads=("d8", "amplitude"), seed: int = 0) -> Path:
    """Write the test teacher of ``env`` (from shipped teacher ``seed``) and fitted ``heads`` under
    ``home/models``, named as a checkout names its seed-0 models."""
    encoder, teacher_head = teacher_modules(env, seed)
    save_teacher(home / "models" / "teachers" / f"{env}_seed0.pt", encoder, teacher_head, ENV_IDS[env],
                 {"test": True, "from": shipped_teacher(env, seed).name})
    for name in heads:
        head = make_head(name, N_ACTIONS[env])
        head.load_state_dict(torch.load(io.BytesIO(_head_bytes(env, name, seed)), weights_only=True))
        save_head(home / "models" / "heads" / f"{env}_seed0_{name}.pt", name, head, N_ACTIONS[env], ENV_IDS[env],
                  state_sha256(encoder.state_dict()), f"models/teachers/{env}_seed0.pt", {"test": True})
    return home
