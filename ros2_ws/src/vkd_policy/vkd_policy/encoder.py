"""The frozen visual encoder f_T: stable-baselines3's NatureCNN, 4x84x84 uint8 -> 512 features.

The module has NatureCNN's layers and state-dict keys (``cnn.0``, ``cnn.2``, ``cnn.4``,
``linear.0``), so an SB3 ``features_extractor`` state dict loads into it unchanged.
Input preprocessing is one of (stored in checkpoints as ``preprocess``):

* ``"scale"``: obs / 255 (SB3's own ``preprocess_obs`` for image spaces);
* ``"invert"``: x = 1 - obs / 255, so the white background is 0 and only the drawn shapes
  excite the first layer; still in [0, 1]. It made DAgger on CartPole converge in two rounds
  instead of stalling (FIELD_NOTES);
* ``"invert_diff"``: the inverted newest frame followed by the scaled successive differences,
  ``[x3, 4(x3 - x2), 4(x2 - x1), 4(x1 - x0)]`` (x0 oldest): motion made explicit, which sped
  up DAgger by about a round (FIELD_NOTES). vkd's staged teachers use it.
"""
from __future__ import annotations

import hashlib

import torch
from torch import nn

FEATURES = 512
PREPROCESS = ("scale", "invert", "invert_diff")
DIFF_GAIN = 4.0


class NatureCNN(nn.Module):
    def __init__(self, n_channels: int = 4, features: int = FEATURES, preprocess: str = "scale"):
        super().__init__()
        if preprocess not in PREPROCESS:
            raise ValueError(f"preprocess must be one of {PREPROCESS}, got {preprocess!r}")
        self.preprocess = preprocess
        self.cnn = nn.Sequential(
            nn.Conv2d(n_channels, 32, kernel_size=8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1), nn.ReLU(),
            nn.Flatten(),
        )
        self.linear = nn.Sequential(nn.Linear(3136, features), nn.ReLU())

    def scale(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.float() / 255.0
        if self.preprocess == "scale":
            return x
        x = 1.0 - x
        if self.preprocess == "invert":
            return x
        return torch.cat([x[:, 3:], DIFF_GAIN * (x[:, 1:] - x[:, :-1]).flip(1)], dim=1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """uint8 (or float in [0, 255]) [B, 4, 84, 84] -> float [B, 512]."""
        return self.linear(self.cnn(self.scale(obs)))


def freeze(encoder: nn.Module) -> nn.Module:
    """Eval mode and no gradients: the encoder is a fixed feature interface."""
    encoder.eval()
    for p in encoder.parameters():
        p.requires_grad_(False)
    return encoder


def state_sha256(state: dict[str, torch.Tensor]) -> str:
    """A hash of a state dict's names, shapes, dtypes and values (order independent)."""
    h = hashlib.sha256()
    for key in sorted(state):
        t = state[key].detach().cpu().contiguous()
        h.update(key.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(str(t.dtype).encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def random_encoder(seed: int = 0, preprocess: str = "scale") -> NatureCNN:
    """A frozen encoder with fixed random weights (for tests before teachers exist)."""
    gen = torch.Generator().manual_seed(seed)
    enc = NatureCNN(preprocess=preprocess)
    with torch.no_grad():
        for p in enc.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * (1.0 / max(p[0].numel(), 1)) ** 0.5)
    return freeze(enc)
