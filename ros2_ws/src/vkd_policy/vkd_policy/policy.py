"""Policy composition: pi_S(o) = argmax h_S(f_T(o)), from checkpoints.

``load_policy(path)`` takes a teacher checkpoint (encoder + teacher head) or a distilled head
checkpoint (composed with its teacher's frozen encoder: ``teacher=`` or the path recorded in the
head's metadata). A checkpoint that carries its own encoder (a teacher, or a head from ``vkd finetune
--unfreeze-last``) always uses that one; ``teacher=`` is then not needed. The result has ``logits(obs)`` and ``act(obs)`` for uint8 observations
[B, 4, 84, 84] (a single [4, 84, 84] observation is accepted too).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from vkd_env.errors import VkdError
from vkd_policy import checkpoint, paths
from vkd_policy.encoder import NatureCNN, freeze, state_sha256
from vkd_policy.heads import make_head


class Policy(nn.Module):
    """A frozen encoder composed with a head."""

    def __init__(self, encoder: NatureCNN, head: nn.Module, metadata: dict, device: str = "cpu"):
        super().__init__()
        self.encoder = freeze(encoder)
        self.head = head.eval()
        self.metadata = metadata
        self.contract = checkpoint.contract(metadata)  # how raw frames become this policy's input
        self.device = torch.device(device)
        self.to(self.device)

    @property
    def n_actions(self) -> int:
        return int(self.metadata["n_actions"])

    def _obs(self, obs) -> torch.Tensor:
        obs = np.asarray(obs)
        if not obs.flags.writeable:  # e.g. np.frombuffer of a message: torch wants writable memory
            obs = obs.copy()
        x = torch.as_tensor(obs, device=self.device)
        if x.dim() == 3:
            x = x[None]
        if x.shape[1:] != self.contract.shape:
            raise VkdError(f"observations must be [B, {', '.join(map(str, self.contract.shape))}] uint8, got {tuple(x.shape)}")
        return x

    @torch.no_grad()
    def features(self, obs) -> torch.Tensor:
        return self.encoder(self._obs(obs))

    @torch.no_grad()
    def logits(self, obs) -> np.ndarray:
        return self.head(self.features(obs)).float().cpu().numpy()

    def act(self, obs) -> np.ndarray:
        return self.logits(obs).argmax(axis=1)


def _encoder_from(ckpt: checkpoint.Checkpoint) -> NatureCNN:
    try:
        enc = NatureCNN(preprocess=ckpt.metadata.get("preprocess", "scale"))
        enc.load_state_dict(ckpt.encoder)
    except (RuntimeError, ValueError, TypeError, KeyError) as error:
        raise VkdError(f"{ckpt.path}: the stored encoder does not fit the NatureCNN encoder "
                       f"({type(error).__name__}: {' '.join(str(error).split())[:300]})",
                       "the checkpoint's metadata and weights disagree; re-create it") from None
    return enc


def load_policy(path: str | Path, teacher: str | Path | None = None, backend: str = "fused",
                device: str = "cpu", expect_head: str | None = None, expect_actions: int | None = None) -> Policy:
    """Load a teacher or head checkpoint as a composed policy; refuse mismatches by name."""
    ckpt = checkpoint.load(path)
    meta = ckpt.metadata
    if expect_head is not None and meta["head"] != expect_head:
        raise VkdError(f"{path} holds a {meta['head']!r} head, not {expect_head!r}", "pass the checkpoint of the head you asked for")
    if expect_actions is not None and int(meta["n_actions"]) != expect_actions:
        raise VkdError(f"{path} has {meta['n_actions']} actions, the environment has {expect_actions}",
                       "use a checkpoint trained for this environment")
    if ckpt.encoder is not None:  # a teacher, or a head fine-tuned with its encoder (vkd finetune --unfreeze-last)
        encoder = _encoder_from(ckpt)
        if teacher is not None and meta["head"] != "teacher" and meta.get("teacher_encoder_sha256"):
            named = checkpoint.load(teacher).metadata["encoder_sha256"]
            if named != meta["teacher_encoder_sha256"]:
                raise VkdError(f"encoder mismatch: {path} was fine-tuned from a teacher with encoder "
                               f"{meta['teacher_encoder_sha256'][:12]}..., {teacher} holds {named[:12]}...",
                               "pass the teacher it was fine-tuned from (or none: the checkpoint carries its encoder)")
    else:
        if teacher is None and not meta.get("teacher"):
            raise VkdError(f"{path} is a {meta['head']!r} head checkpoint that names no teacher", "pass teacher=")
        teacher_path = Path(teacher) if teacher is not None else paths.repo_root() / meta["teacher"]
        tckpt = checkpoint.load(teacher_path)
        if tckpt.encoder is None:
            raise VkdError(f"{teacher_path} has no encoder", "pass a teacher checkpoint as teacher=")
        if tckpt.metadata["encoder_sha256"] != meta["encoder_sha256"]:
            raise VkdError(f"encoder mismatch: {path} was trained on encoder {meta['encoder_sha256'][:12]}..., "
                           f"{teacher_path} holds {tckpt.metadata['encoder_sha256'][:12]}...",
                           "compose the head with the teacher it was distilled from")
        if tckpt.metadata["n_actions"] != meta["n_actions"] or tckpt.metadata["env_id"] != meta["env_id"]:
            raise VkdError(f"{path} ({meta['env_id']}, {meta['n_actions']} actions) does not fit teacher {teacher_path} "
                           f"({tckpt.metadata['env_id']}, {tckpt.metadata['n_actions']} actions)", "use the matching teacher")
        encoder = _encoder_from(tckpt)
        teacher_contract = checkpoint.contract(tckpt.metadata)
        if meta.get("observation") is not None and checkpoint.contract(meta) != teacher_contract:
            raise VkdError(f"{path} was distilled for observations {meta['observation']}, its teacher {teacher_path} "
                           f"takes {teacher_contract.to_dict()}", "compose the head with the teacher it was distilled from")
        meta = {**meta, "preprocess": tckpt.metadata.get("preprocess", "scale"), "observation": teacher_contract.to_dict()}
    if checkpoint.contract(meta).shape != (4, 84, 84):
        raise VkdError(f"{path}: its observation contract asks for {checkpoint.contract(meta).shape}, the NatureCNN "
                       "encoder takes (4, 84, 84)", "re-create the checkpoint")
    head = make_head(meta["head"], int(meta["n_actions"]), backend=backend)
    try:
        head.load_state_dict(ckpt.head)
    except (RuntimeError, ValueError, TypeError, KeyError) as error:
        raise VkdError(f"{path}: the stored weights do not fit a {meta['head']!r} head with {meta['n_actions']} actions "
                       f"({type(error).__name__}: {' '.join(str(error).split())[:300]})",
                       "the checkpoint's metadata and weights disagree; re-create it") from None
    return Policy(encoder, head, meta, device)


def save_teacher(path, encoder: NatureCNN, head: nn.Module, env_id: str, config: dict) -> Path:
    import dataclasses

    observation = dataclasses.replace(checkpoint.DEFAULT, value=encoder.preprocess).to_dict()
    return checkpoint.save(path, {"head": "teacher", "n_actions": head.action_net.out_features, "env_id": env_id,
                                  "preprocess": encoder.preprocess, "observation": observation, "config": config},
                           head.state_dict(), encoder.state_dict())


def save_head(path, head_name: str, head: nn.Module, n_actions: int, env_id: str, encoder_sha256: str,
              teacher: str, config: dict, observation: dict | None = None) -> Path:
    """``observation``: the teacher's contract (``Policy.contract.to_dict()``); it travels with the head."""
    meta = {"head": head_name, "n_actions": n_actions, "env_id": env_id, "encoder_sha256": encoder_sha256,
            "teacher": teacher, "config": config}
    if observation is not None:
        meta["observation"] = observation
    return checkpoint.save(path, meta, head.state_dict())


__all__ = ["Policy", "load_policy", "save_teacher", "save_head", "state_sha256"]
