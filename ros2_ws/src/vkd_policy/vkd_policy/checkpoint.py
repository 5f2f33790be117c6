"""Policy checkpoints: state dicts plus JSON metadata, loadable with ``torch.load(weights_only=True)``.

A file is a dict ``{"format": "vkd-policy-1", "metadata": <JSON string>, "head": state_dict,
"encoder": state_dict (teachers only)}``. Metadata: ``head`` (teacher|d512|...), ``n_actions``,
``env_id``, ``encoder_sha256`` (of the frozen encoder it was trained on), ``preprocess``,
``config`` (the training configuration), ``vkd_version``; heads also name their ``teacher``.

A teacher checkpoint carries the frozen encoder f_T and its linear policy layer. A distilled head
checkpoint carries only the head and the hash of the encoder it needs; it is composed with its
teacher's encoder at load time, and refused if the hashes differ.
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from vkd_env.errors import VkdError
from vkd_policy.encoder import state_sha256

FORMAT = "vkd-policy-1"
VERSION = "0.1.0"


@dataclass
class Checkpoint:
    metadata: dict[str, Any]
    head: dict[str, torch.Tensor]
    encoder: dict[str, torch.Tensor] | None = None
    path: Path | None = field(default=None, compare=False)

    @property
    def kind(self) -> str:
        return self.metadata["head"]


def save(path: str | Path, metadata: dict[str, Any], head: dict, encoder: dict | None = None) -> Path:
    """Write atomically (a temp file renamed into place): an interrupted save never leaves half a file."""
    path = Path(path)
    meta = {"vkd_version": VERSION, **metadata}
    if encoder is not None:
        meta["encoder_sha256"] = state_sha256(encoder)
    for key in ("head", "n_actions", "env_id", "encoder_sha256"):
        if key not in meta:
            raise ValueError(f"checkpoint metadata needs {key!r}")
    blob = {"format": FORMAT, "metadata": json.dumps(meta, sort_keys=True),
            "head": {k: v.detach().cpu() for k, v in head.items()}}
    if encoder is not None:
        blob["encoder"] = {k: v.detach().cpu() for k, v in encoder.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    os.close(fd)
    try:
        torch.save(blob, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load(path: str | Path) -> Checkpoint:
    path = Path(path)
    if not path.is_file():
        raise VkdError(f"checkpoint {path} does not exist",
                       "check the path; teachers live in models/teachers/, heads are written by `vkd distill --out`")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - any unreadable file is the user's to fix
        raise VkdError(f"{path} is not a readable torch checkpoint ({type(error).__name__}: {error})",
                       "pass a .pt file written by vkd (vkd teacher / vkd distill)") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise VkdError(f"{path} is not a vkd policy checkpoint (format {blob.get('format') if isinstance(blob, dict) else type(blob).__name__})",
                       "pass a .pt file written by vkd (vkd teacher / vkd distill)")
    meta = json.loads(blob["metadata"])
    if blob.get("encoder") is not None and state_sha256(blob["encoder"]) != meta["encoder_sha256"]:
        raise VkdError(f"{path}: the encoder weights do not match their recorded sha256 (corrupted file?)",
                       "re-create the checkpoint")
    return Checkpoint(meta, blob["head"], blob.get("encoder"), path)
