"""Where vkd finds its shipped models and writes its outputs.

The repository root is found from this file's location (the workspace is built with
``--symlink-install``, so installed modules point into the source tree). ``VKD_HOME``
overrides it, for installs outside a checkout.
"""
from __future__ import annotations

import os
from pathlib import Path


def repo_root() -> Path:
    """The vkd checkout this code runs from (or ``$VKD_HOME``)."""
    override = os.environ.get("VKD_HOME")
    if override:
        return Path(override).expanduser().resolve()
    here = Path(__file__).resolve()
    for parent in here.parents:
        if (parent / "ros2_ws" / "src").is_dir() and (parent / "requirements.txt").is_file():
            return parent
    return Path.cwd()


def models_dir() -> Path:
    return repo_root() / "models"


def default_teacher_path(env: str, seed: int = 0) -> Path:
    """The shipped teacher checkpoint for ``env`` (``models/teachers/<env>_seed<N>.pt``)."""
    return models_dir() / "teachers" / f"{env}_seed{seed}.pt"


def default_head_path(env: str, head: str, seed: int = 0) -> Path:
    """The shipped distilled head for ``env`` (``models/heads/<env>_seed<N>_<head>.pt``)."""
    return models_dir() / "heads" / f"{env}_seed{seed}_{head}.pt"


def shipped_teacher(env: str, seed: int = 0) -> Path:
    """:func:`default_teacher_path`, or a VkdError naming the missing file and the command that makes it (vkd
    ships teachers for the builtins only; any other env's is trained here)."""
    from vkd_env.errors import VkdError

    path = default_teacher_path(env, seed)
    if not path.is_file():
        raise VkdError(f"no shipped teacher for {env}: {path} does not exist",
                       f"train one with `vkd teacher --env {env} --seed {seed} --route staged --out {path}`")
    return path


def shipped_head(env: str, head: str, seed: int = 0) -> Path:
    """:func:`default_head_path`, or a VkdError naming the missing file and how to distil it."""
    from vkd_env.errors import VkdError

    path = default_head_path(env, head, seed)
    if not path.is_file():
        raise VkdError(f"no shipped {head} head for {env}: {path} does not exist",
                       f"distil one: `vkd record --teacher {default_teacher_path(env, seed)} --env {env} --out BAG`, "
                       f"`vkd distill --bag BAG --head {head} --out DIR`, then copy DIR/best.pt to {path}")
    return path
