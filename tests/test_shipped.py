"""The shipped heads (``models/heads/``): the files the manifest names, the evaluations it records,
and the documented command serving them on a checkout with nothing else set up.

``models/heads/manifest.json`` is written by ``tools/ship_heads.py`` from ``vkd sweep
configs/shipped_heads.yaml``, whose runs repeat the paper grid's teacher-0 runs exactly.
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import sys
from pathlib import Path

import pytest

from rosclient import Client
from vkd_policy import load_policy, paths
from vkd_policy.heads import make_head
from vkd_train.learn.evaluation import evaluate

ROOT = Path(__file__).resolve().parents[1]
HEADS_DIR = ROOT / "models" / "heads"
MANIFEST = json.loads((HEADS_DIR / "manifest.json").read_text())["heads"]
ROS2 = str(Path(sys.executable).parent / "ros2")


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _shipped_returns(entry: dict) -> list[float]:
    return next(e["returns"] for e in entry["evaluations"] if e["epoch"] == entry["shipped_epoch"])


def test_every_head_of_teacher_seed_0_is_shipped_with_its_hashes():
    assert sorted(MANIFEST) == sorted(f"{env}/{head}" for env in ("cartpole", "acrobot")
                                      for head in ("d512", "d16", "d8", "angle", "amplitude"))
    for key, entry in MANIFEST.items():
        path = HEADS_DIR / entry["file"]
        assert path == paths.default_head_path(entry["env"], entry["head"])  # where head_node looks
        assert _sha(path) == entry["sha256"], key
        assert _sha(ROOT / entry["teacher"]) == entry["teacher_sha256"], key
        assert path.stat().st_size < 200_000, key  # KBs, not MBs
        n_actions = 2 if entry["env"] == "cartpole" else 3
        assert sum(p.numel() for p in make_head(entry["head"], n_actions).parameters()) == entry["head_parameters"]
        assert len(_shipped_returns(entry)) == 100


@pytest.mark.slow
@pytest.mark.parametrize("key", sorted(MANIFEST))
def test_a_shipped_head_plays_the_episodes_its_manifest_records(key):
    """Loaded as head_node loads it (the teacher from the head's own metadata, relative to the checkout),
    its first episodes at the evaluation seed return what the manifest says, episode by episode."""
    entry = MANIFEST[key]
    policy = load_policy(HEADS_DIR / entry["file"])
    assert policy.metadata["head"] == entry["head"] and policy.contract.value == policy.metadata["preprocess"]
    n = 1 if entry["env"] == "cartpole" else 3
    got = evaluate(policy.act, entry["env"], n, entry["eval_seed"], n_envs=n)["returns"]
    assert [float(r) for r in got] == _shipped_returns(entry)[:n], key


@pytest.fixture
def client():
    c = Client("vkd_test_shipped")
    yield c
    c.close()


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("env,frames", [("cartpole", False), ("acrobot", False), ("cartpole", True)],
                         ids=["cartpole", "acrobot", "cartpole-frames"])
def test_the_documented_command_serves_the_shipped_angle_head(procs, client, env, frames):
    """`ros2 run vkd_policy head_node --ros-args -p head:=angle` with no checkpoint parameter and no
    VKD_HOME: the shipped head answers, and an env_node episode at the evaluation seed returns what
    in-process evaluation of the shipped head returned for it; also with the env publishing full-size
    rgb8 frames and the head stacking them (``input:=frames``)."""
    entry = MANIFEST[f"{env}/angle"]
    environ = {k: v for k, v in os.environ.items() if k != "VKD_HOME"}
    # the env first: lockstep, it waits for a policy, so this client matches it before episode 0 can end
    frame_args = ["-p", "publish:=frames", "-p", "frame_format:=rgb8"] if frames else []
    n = 1 if frames else 2  # full-size frames render with gymnasium's renderer: one episode is enough
    procs.start([ROS2, "run", "vkd_env", "env_node", "--ros-args", "-p", f"env:={env}", "-p", f"episodes:={n}",
                 "-p", f"seed:={entry['eval_seed']}", *frame_args], env=environ)
    client.spin_until(lambda: client.observations or client.node.count_publishers("/vkd/image"), 60, "the env")
    client.spin(1.0)  # the episode writer matched too (discovery of one participant's writers comes together)
    head_args = ["-p", "head:=angle"] + ([] if env == "cartpole" else ["-p", f"env:={env}"]) + (
        ["-p", "input:=frames"] if frames else [])
    head = procs.start([ROS2, "run", "vkd_policy", "head_node", "--ros-args", *head_args], env=environ)
    client.spin_until(lambda: len(client.episodes) >= n, 120, f"{n} episodes")
    assert [float(e["return"]) for e in client.episodes[:n]] == _shipped_returns(entry)[:n]
    # /diagnostics is 1 Hz and its counts are cumulative: the message on hand may predate the episodes
    # (acrobot's two can end within one period), so wait for one that counts an answer for every step
    steps = sum(int(e["length"]) for e in client.episodes[:n])
    client.spin_until(lambda: int(client.diagnostics.get("vkd/head_node", {}).get("actions", -1)) >= steps, 10,
                      f"the head's diagnostics counting {steps} actions")
    assert client.diagnostics["vkd/head_node"]["head"] == "angle"
    head.send_signal(signal.SIGINT)
    assert head.wait(timeout=20) == 0
