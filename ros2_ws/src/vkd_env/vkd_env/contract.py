"""The observation contract: how a raw camera frame becomes a policy's input.

One implementation, used by every path that turns pixels into observations: the pixel envs
(:class:`vkd_env.envs.PixelEnv`), ``env_node`` (which publishes what the env gives), the recorder and
the dataset reader (which store and read those stacks), evaluation, and ``head_node``'s ``frames``
input (which converts camera images itself). A checkpoint carries its contract in its metadata
(``observation``, written by :meth:`ObservationContract.to_dict`), so a policy says how it must be
fed; a checkpoint without the field gets :data:`DEFAULT`, the contract every vkd checkpoint so far
was trained with.

Version 1 (the only one):

* ``color="gray"``: an RGB frame is converted with OpenCV's ``COLOR_RGB2GRAY`` (BT.601 weights in
  OpenCV's fixed-point rounding); BGR and alpha layouts are converted to RGB order first (by the
  matching OpenCV code, which gives the same grey); a one-channel frame is taken as grey already.
* ``size=(84, 84)`` (height, width), ``interpolation="area"``: ``cv2.resize`` with ``INTER_AREA``
  (a frame already 84x84 is used as it is: INTER_AREA at scale 1 is the identity).
* ``stack=4``, ``order="oldest_first"``: the observation is uint8 [stack, H, W], frame 0 the oldest.
* ``padding="reset"``: after a reset the first frame fills every slot (gymnasium's
  ``FrameStackObservation(padding_type="reset")``).
* ``value``: the value preprocessing inside the encoder, its ``preprocess`` (``scale``: obs / 255;
  ``invert``, ``invert_diff``: see :mod:`vkd_policy.encoder`, which implements them). A checkpoint's
  contract always states its encoder's.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from vkd_env.errors import VkdError

VERSION = 1
# A frame this many pixels or more is refused before anything is allocated for it (8K UHD fits).
MAX_PIXELS = 7680 * 4320
# encoding -> (channels, OpenCV conversion to grey, None for one channel)
ENCODINGS = {"mono8": (1, None), "8UC1": (1, None), "rgb8": (3, "COLOR_RGB2GRAY"), "8UC3": (3, "COLOR_RGB2GRAY"),
             "bgr8": (3, "COLOR_BGR2GRAY"), "rgba8": (4, "COLOR_RGBA2GRAY"), "bgra8": (4, "COLOR_BGRA2GRAY")}
_FIELDS = ("version", "color", "height", "width", "interpolation", "stack", "order", "padding", "value")
_CHOICES = {"color": ("gray",), "interpolation": ("area",), "order": ("oldest_first",), "padding": ("reset",),
            "value": ("scale", "invert", "invert_diff")}


@dataclass(frozen=True)
class ObservationContract:
    """How frames become an observation; see the module docstring for each field's meaning."""

    version: int = VERSION
    color: str = "gray"
    height: int = 84
    width: int = 84
    interpolation: str = "area"
    stack: int = 4
    order: str = "oldest_first"
    padding: str = "reset"
    value: str = "scale"

    def __post_init__(self) -> None:
        if type(self.version) is not int or self.version != VERSION:
            raise VkdError(f"observation contract version {self.version!r} is not known to this vkd (knows {VERSION})",
                           "update vkd, or re-create the checkpoint with this version")
        for name, choices in _CHOICES.items():
            if getattr(self, name) not in choices:
                raise VkdError(f"observation contract: {name}={getattr(self, name)!r} is not one of {', '.join(choices)}",
                               "the checkpoint's metadata is damaged or from a newer vkd")
        for name, high in (("height", 4096), ("width", 4096), ("stack", 64)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= high:
                raise VkdError(f"observation contract: {name}={value!r} must be an integer in [1, {high}]",
                               "the checkpoint's metadata is damaged")

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.stack, self.height, self.width)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data) -> "ObservationContract":
        """The contract stored in checkpoint metadata; ``None`` (an older checkpoint) gives :data:`DEFAULT`."""
        if data is None:
            return DEFAULT
        if not isinstance(data, dict):
            raise VkdError(f"observation contract must be a mapping, got {type(data).__name__}",
                           "the checkpoint's metadata is damaged")
        unknown = sorted(set(data) - set(_FIELDS))
        if unknown:
            raise VkdError(f"observation contract has unknown fields {unknown}", "update vkd, or re-create the checkpoint")
        return cls(**data)

    # ------------------------------------------------------------------ one frame
    def frame(self, image: np.ndarray, encoding: str = "rgb8") -> np.ndarray:
        """A raw frame (uint8 [H, W] or [H, W, C] in ``encoding``) as the policy's uint8 [height, width]."""
        image = np.asarray(image)
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding {encoding!r} is not supported (use one of {', '.join(ENCODINGS)})")
        channels, code = ENCODINGS[encoding]
        if image.dtype != np.uint8:
            raise ValueError(f"dtype {image.dtype} is not uint8")
        if image.ndim == 2 and channels == 1:
            image = image[:, :, None]
        if image.ndim != 3 or image.shape[2] != channels:
            raise ValueError(f"size {image.shape} does not fit {encoding} ({channels} channels)")
        h, w = image.shape[:2]
        if h < 1 or w < 1 or h * w >= MAX_PIXELS:
            raise ValueError(f"size {w}x{h} is outside 1x1 .. {MAX_PIXELS} pixels")
        import cv2

        grey = image[:, :, 0] if code is None else cv2.cvtColor(np.ascontiguousarray(image), getattr(cv2, code))
        if grey.shape != (self.height, self.width):
            grey = cv2.resize(grey, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(grey, dtype=np.uint8)

    def stacker(self) -> "FrameStack":
        return FrameStack(self)


class FrameStack:
    """The observation stack of a contract: ``reset(frame)`` pads with the frame, ``push`` appends."""

    def __init__(self, contract: "ObservationContract | None" = None) -> None:
        self.contract = contract or DEFAULT
        self.frames = np.zeros(self.contract.shape, dtype=np.uint8)

    def reset(self, frame: np.ndarray) -> np.ndarray:
        self.frames[:] = frame
        return self.frames.copy()

    def push(self, frame: np.ndarray) -> np.ndarray:
        self.frames[:-1] = self.frames[1:]
        self.frames[-1] = frame
        return self.frames.copy()


DEFAULT = ObservationContract()


def stack_frames(frames, contract: ObservationContract = DEFAULT, encoding: str = "rgb8") -> np.ndarray:
    """The observations of one episode's raw frames (frame 0 right after the reset): uint8 [T, stack, H, W]."""
    stack = contract.stacker()
    out = []
    for k, image in enumerate(frames):
        frame = contract.frame(image, encoding)
        out.append(stack.reset(frame) if k == 0 else stack.push(frame))
    return np.stack(out)
