"""Provenance of a KD bag: what :func:`build` records when ``vkd record`` starts (teacher and its
sha256, env id, seeds, versions, git commit, command) and :func:`read` gives back from a finished
bag's ``metadata.yaml`` (``custom_data``)."""
from __future__ import annotations

import hashlib
import subprocess
import sys
import time
from importlib import metadata as importlib_metadata
from pathlib import Path


from vkd_env.envs import spec

PACKAGES = ("torch", "gymnasium", "pennylane", "pennylane_lightning", "rosbags", "mcap", "numpy", "opencv-python-headless",
            "stable_baselines3", "ros-jazzy-rclpy")


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def git_commit() -> str:
    from vkd_policy.paths import repo_root

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo_root(), capture_output=True, text=True,
                                timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo_root(),
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (commit or "unknown") + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def package_versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            pass
    return out


def build(teacher: Path, env: str, seed: int, episodes: int, renderer: str = "fast") -> dict:
    from vkd_policy.checkpoint import VERSION

    return {"teacher": str(teacher), "teacher_sha256": file_sha256(teacher), "env_id": spec(env).id,
            "renderer": renderer, "seed": seed, "episode_seeds": f"{seed}..{seed + episodes - 1}" if episodes > 0 else f"{seed} + k for episode k",
            "episodes": episodes, "vkd_version": VERSION, "git_commit": git_commit(),
            "packages": package_versions(), "command": " ".join(sys.argv), "python": sys.version.split()[0],
            "created_unix": int(time.time())}


def read(path: str | Path) -> dict:
    """What a finished bag's metadata.yaml records of its making (``custom_data``: teacher and its
    sha256, env id, seeds, versions...); {} if nothing."""
    from vkd_train.bags.metadata import read_metadata

    meta = read_metadata(Path(path))
    return meta.get("custom_data") or {}
