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


def model_tag(env: str) -> str:
    """The env part of a shipped model's file name: a builtin's short name whether given by name or vkd id
    (``vkd/CartPolePixels-v0`` -> ``cartpole``), else the gymnasium id with ``/`` and ``:`` made ``_``
    (``LunarLander-v3``; ``ALE/Pong-v5`` -> ``ALE_Pong-v5``), one file name in one folder."""
    from vkd_env.envs import _builtin

    name = _builtin(env)
    return name if name is not None else str(env).replace("/", "_").replace(":", "_")


def default_teacher_path(env: str, seed: int = 0) -> Path:
    """The shipped teacher checkpoint for ``env`` (``models/teachers/<tag>_seed<N>.pt``, :func:`model_tag`)."""
    return models_dir() / "teachers" / f"{model_tag(env)}_seed{seed}.pt"


def default_head_path(env: str, head: str, seed: int = 0) -> Path:
    """The shipped distilled head for ``env`` (``models/heads/<tag>_seed<N>_<head>.pt``, :func:`model_tag`)."""
    return models_dir() / "heads" / f"{model_tag(env)}_seed{seed}_{head}.pt"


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
