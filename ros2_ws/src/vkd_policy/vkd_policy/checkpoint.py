"""Policy checkpoints: state dicts plus JSON metadata, loadable with ``torch.load(weights_only=True)``.

A file is a dict ``{"format": "vkd-policy-1", "metadata": <JSON string>, "head": state_dict,
"encoder": state_dict (teachers only)}``. Metadata: ``head`` (teacher|d512|...), ``n_actions``,
``env_id``, ``encoder_sha256`` (of the frozen encoder it was trained on), ``preprocess``,
``config`` (the training configuration), ``vkd_version``; heads also name their ``teacher``.
``observation`` is the observation contract (:mod:`vkd_env.contract`, how a raw frame becomes the
input); a checkpoint written before it existed gets the default contract with its ``preprocess``
(:func:`contract`).

A teacher checkpoint carries the frozen encoder f_T and its linear policy layer. A distilled head
checkpoint carries only the head and the hash of the encoder it needs; it is composed with its
teacher's encoder at load time, and refused if the hashes differ.
"""
from __future__ import annotations

import json
import os
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from vkd_env.contract import DEFAULT, ObservationContract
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


FIX = "pass a .pt file written by vkd (vkd teacher / vkd distill), or re-create the checkpoint"
HEAD_KINDS = ("teacher", "d512", "d16", "d8", "angle", "amplitude")
MAX_ACTIONS = 64


def _state_dict(path: Path, blob: dict, key: str) -> dict[str, torch.Tensor]:
    state = blob[key]
    if not isinstance(state, dict) or not state:
        raise VkdError(f"{path}: {key!r} is {type(state).__name__ if not isinstance(state, dict) else 'empty'}, "
                       "expected a state dict of tensors", FIX)
    for name, value in state.items():
        if not isinstance(name, str) or not isinstance(value, torch.Tensor):
            raise VkdError(f"{path}: {key!r} entry {name!r} has type {type(value).__name__}, expected a tensor", FIX)
        if value.is_sparse or value.is_quantized or value.is_complex() or value.dtype == torch.bool:
            raise VkdError(f"{path}: {key!r} entry {name!r} has an unsupported tensor kind ({value.dtype}, {value.layout})",
                           FIX)
    return dict(state)


def _metadata(path: Path, raw) -> dict[str, Any]:
    if not isinstance(raw, str):
        raise VkdError(f"{path}: its metadata has type {type(raw).__name__}, expected a JSON string", FIX)
    try:
        meta = json.loads(raw)
    except RecursionError:
        raise VkdError(f"{path}: its metadata nests too deeply to be a vkd checkpoint's", FIX) from None
    except ValueError as error:
        raise VkdError(f"{path}: its metadata is not valid JSON ({error})", FIX) from None
    if not isinstance(meta, dict):
        raise VkdError(f"{path}: its metadata is a JSON {type(meta).__name__}, expected an object", FIX)
    missing = [k for k in ("head", "n_actions", "env_id", "encoder_sha256") if k not in meta]
    if missing:
        raise VkdError(f"{path}: its metadata lacks {', '.join(missing)} (an old-format or foreign checkpoint?)", FIX)
    if meta["head"] not in HEAD_KINDS:
        raise VkdError(f"{path}: metadata head={meta['head']!r} is not one of {', '.join(HEAD_KINDS)}", FIX)
    n = meta["n_actions"]
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_ACTIONS:
        raise VkdError(f"{path}: metadata n_actions={n!r} is not an integer in [1, {MAX_ACTIONS}]", FIX)
    for key in ("env_id", "encoder_sha256"):
        if not isinstance(meta[key], str) or not meta[key]:
            raise VkdError(f"{path}: metadata {key}={meta[key]!r} is not a non-empty string", FIX)
    for key in ("teacher", "preprocess"):
        if key in meta and not isinstance(meta[key], str):
            raise VkdError(f"{path}: metadata {key}={meta[key]!r} is not a string", FIX)
    try:
        contract(meta)
    except (VkdError, TypeError) as error:
        raise VkdError(f"{path}: metadata observation: {error}", FIX) from None
    return meta


def contract(meta: dict[str, Any]) -> ObservationContract:
    """The observation contract of a checkpoint's metadata (the default one for older checkpoints)."""
    import dataclasses

    preprocess = meta.get("preprocess", "scale")
    if meta.get("observation") is None:
        return dataclasses.replace(DEFAULT, value=preprocess)
    found = ObservationContract.from_dict(meta["observation"])
    if "preprocess" in meta and found.value != preprocess:
        raise VkdError(f"its contract's value={found.value!r} disagrees with preprocess={preprocess!r}")
    return found


def _check_zip(path: Path) -> None:
    """Every torch checkpoint vkd writes is a zip archive: check its structure and CRCs first, so a
    truncated or bit-flipped file is named as such (and never reaches torch's C++ reader damaged)."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as archive:
            packed = [i.filename for i in archive.infolist() if i.compress_type != zipfile.ZIP_STORED]
            if packed:  # torch stores its members; a compressed one could inflate to anything (a zip bomb)
                raise VkdError(f"{path} is not a checkpoint vkd or torch wrote: member {packed[0]!r} is compressed "
                               "(torch stores members uncompressed)", FIX)
            bad = archive.testzip()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError, RuntimeError, NotImplementedError,
            OverflowError, KeyError, IndexError, TypeError, UnicodeDecodeError, struct.error) as error:
        raise VkdError(f"{path} is not a readable torch checkpoint: damaged or truncated zip archive "
                       f"({type(error).__name__}: {error})", FIX) from None
    if bad is not None:
        raise VkdError(f"{path} is corrupted: member {bad!r} fails its CRC check (truncated or damaged file)", FIX)


def load(path: str | Path) -> Checkpoint:
    """Read a checkpoint; any malformed file (damaged, truncated, not vkd's, wrong types or keys, an
    old format) raises :class:`VkdError` naming the file and the problem, never another exception."""
    path = Path(path)
    if not path.is_file():
        raise VkdError(f"checkpoint {path} does not exist",
                       "check the path; teachers live in models/teachers/, heads are written by `vkd distill --out`")
    _check_zip(path)
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - any unreadable file is the user's to fix
        raise VkdError(f"{path} is not a readable torch checkpoint ({type(error).__name__}: {str(error)[:300]})",
                       FIX) from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise VkdError(f"{path} is not a {FORMAT} checkpoint (format {found!r}: an old-format or foreign file)", FIX)
    if "metadata" not in blob or "head" not in blob:
        raise VkdError(f"{path} lacks {' and '.join(k for k in ('metadata', 'head') if k not in blob)}", FIX)
    meta = _metadata(path, blob["metadata"])
    head = _state_dict(path, blob, "head")
    encoder = _state_dict(path, blob, "encoder") if blob.get("encoder") is not None else None
    if encoder is not None:
        try:
            digest = state_sha256(encoder)
        except Exception as error:  # noqa: BLE001
            raise VkdError(f"{path}: its encoder weights cannot be hashed ({type(error).__name__}: {error})", FIX) from None
        if digest != meta["encoder_sha256"]:
            raise VkdError(f"{path}: the encoder weights do not match their recorded sha256 (corrupted file?)",
                           "re-create the checkpoint")
    return Checkpoint(meta, head, encoder, path)
