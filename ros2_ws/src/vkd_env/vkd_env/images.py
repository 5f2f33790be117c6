"""Camera frames as ROS messages: ``sensor_msgs/Image`` and ``sensor_msgs/CompressedImage``, both ways.

Pure functions (no node): ``env_node`` and ``camera_node`` publish frames with :func:`frame_to_image`
and :func:`frame_to_compressed`; ``head_node``'s ``frames`` input reads them back with
:func:`image_to_array` / :func:`compressed_to_array` and turns them into the policy's input with the
checkpoint's observation contract (:mod:`vkd_env.contract`, the one implementation of that step).

Every reader checks sizes before it touches or allocates anything: an unknown encoding, a 0x0
image, a frame of :data:`~vkd_env.contract.MAX_PIXELS` pixels or more, ``step < width * channels``,
data shorter than ``step * height``, and compressed bytes that do not decode (or that declare a size
over the limit in their header, checked before decoding) raise ``ValueError`` whose message starts
with the kind (``encoding``, ``size``, ``step``, ``data``, ``compressed``), for the node's counters.
"""
from __future__ import annotations

import os
import struct

# OpenCV's own ceiling on a decoded image, read once at its first decode: the same limit as ours, a
# second guard behind the header checks below
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", "33177600")

import numpy as np
from sensor_msgs.msg import CompressedImage, Image

from vkd_env.contract import ENCODINGS, MAX_PIXELS
from vkd_env.topics import ns_to_stamp

KINDS = ("encoding", "size", "step", "data", "compressed")


def frame_to_image(frame: np.ndarray, encoding: str, stamp_ns: int, frame_id: str) -> Image:
    """uint8 [H, W] (mono8/8UC1) or [H, W, C] in ``encoding`` -> ``sensor_msgs/Image``."""
    channels = ENCODINGS[encoding][0]
    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    if frame.ndim == 2:
        frame = frame[:, :, None]
    if frame.ndim != 3 or frame.shape[2] != channels:
        raise ValueError(f"size {frame.shape} does not fit {encoding}")
    msg = Image(encoding=encoding, height=int(frame.shape[0]), width=int(frame.shape[1]), is_bigendian=0,
                step=int(frame.shape[1] * channels))
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.data = frame.tobytes()
    return msg


#: ``sensor_msgs/CompressedImage`` formats vkd writes (``compression`` of env_node and camera_node):
#: png is lossless, jpeg (quality 95) is lossy.
COMPRESSIONS = ("png", "jpeg")


def frame_to_compressed(frame: np.ndarray, encoding: str, stamp_ns: int, frame_id: str, fmt: str = "png",
                        jpeg_quality: int = 95) -> CompressedImage:
    """A frame compressed as ``png`` (lossless) or ``jpeg``; ``format`` is ``"<encoding>; <fmt> compressed
    bgr8"`` (image_transport's wording) for colour frames and ``"mono8; <fmt> compressed mono8"`` for grey."""
    import cv2

    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    channels = ENCODINGS[encoding][0]
    if channels == 1:
        pixels, packed = frame.reshape(frame.shape[0], frame.shape[1]), "mono8"
    else:
        to_bgr = {"rgb8": cv2.COLOR_RGB2BGR, "8UC3": cv2.COLOR_RGB2BGR, "bgr8": None, "rgba8": cv2.COLOR_RGBA2BGR,
                  "bgra8": cv2.COLOR_BGRA2BGR}[encoding]
        pixels, packed = (frame if to_bgr is None else cv2.cvtColor(frame, to_bgr)), "bgr8"
    ext, params = (".png", [cv2.IMWRITE_PNG_COMPRESSION, 1]) if fmt == "png" else (
        ".jpg", [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    ok, buf = cv2.imencode(ext, pixels, params)
    if not ok:
        raise ValueError(f"compressed: OpenCV could not encode a {frame.shape} frame as {fmt}")
    msg = CompressedImage(format=f"{encoding if channels > 1 else 'mono8'}; {fmt} compressed {packed}")
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.data = buf.tobytes()
    return msg


def _check_size(height: int, width: int) -> None:
    if height < 1 or width < 1:
        raise ValueError(f"size {width}x{height}: an empty image")
    if height * width >= MAX_PIXELS:
        raise ValueError(f"size {width}x{height} is {height * width} pixels, over the limit of {MAX_PIXELS}")


def image_to_array(msg: Image) -> tuple[np.ndarray, str]:
    """``sensor_msgs/Image`` -> (uint8 [H, W, C] view of its data, encoding); ``ValueError`` by kind."""
    if msg.encoding not in ENCODINGS:
        raise ValueError(f"encoding {msg.encoding!r} is not supported (use one of {', '.join(ENCODINGS)})")
    channels = ENCODINGS[msg.encoding][0]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    _check_size(height, width)
    if step < width * channels:
        raise ValueError(f"step {step} is less than width x channels = {width * channels}")
    if len(msg.data) < step * height:
        raise ValueError(f"data length {len(msg.data)} is shorter than step x height = {step * height}")
    if msg.is_bigendian not in (0, 1, False, True):
        raise ValueError(f"data: is_bigendian={msg.is_bigendian!r}")
    raw = np.frombuffer(msg.data, dtype=np.uint8, count=step * height).reshape(height, step)
    return raw[:, :width * channels].reshape(height, width, channels), msg.encoding


def _declared_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a PNG or JPEG header, or None if neither (then it is refused); ``ValueError``
    for a header OpenCV would read differently or for more than 8 bits per sample."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if len(data) < 26 or data[12:16] != b"IHDR":
            raise ValueError("compressed: a PNG without its IHDR header")
        width, height = struct.unpack(">II", data[16:24])
        if data[24] > 8:
            raise ValueError(f"compressed: a {data[24]}-bit PNG, only 8-bit images are supported")
        return height, width
    if data[:2] == b"\xff\xd8":
        k, segments = 2, 0
        while k < len(data):
            segments += 1
            if segments > 4096:  # real JPEGs have a handful before the frame header; this bounds hostile ones
                raise ValueError("compressed: a JPEG with more than 4096 segments before its frame header")
            if data[k] != 0xFF:
                raise ValueError("compressed: a damaged JPEG (marker expected)")
            fill = k
            while k < len(data) and data[k] == 0xFF:  # fill bytes before a marker (libjpeg skips them too)
                k += 1
            if k - fill > 65536:
                raise ValueError("compressed: a JPEG with more than 64 KiB of fill bytes")
            if k >= len(data):
                break
            marker = data[k]
            k += 1
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length
                continue
            if marker in (0xD9, 0xDA):  # end of image, or scan data before any frame header
                break
            if k + 2 > len(data):
                break
            length = struct.unpack(">H", data[k:k + 2])[0]
            if length < 2:
                raise ValueError("compressed: a damaged JPEG (segment length < 2)")
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                if k + 7 > len(data):
                    break
                precision, height, width = data[k + 2], *struct.unpack(">HH", data[k + 3:k + 7])
                if precision != 8:
                    raise ValueError(f"compressed: a {precision}-bit JPEG, only 8-bit images are supported")
                return height, width
            k += length
        raise ValueError("compressed: a JPEG without a frame header")
    return None


def compressed_to_array(msg: CompressedImage) -> tuple[np.ndarray, str]:
    """``sensor_msgs/CompressedImage`` (png or jpeg) -> (uint8 [H, W, C], encoding of the pixels)."""
    import cv2

    data = bytes(msg.data)
    if not data:
        raise ValueError("compressed: no data")
    declared = _declared_size(data)
    if declared is None:
        raise ValueError(f"compressed: neither PNG nor JPEG (format {msg.format!r})")
    _check_size(*declared)
    pixels = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if pixels is None:
        raise ValueError(f"compressed: OpenCV cannot decode these {len(data)} bytes (format {msg.format!r})")
    if pixels.dtype != np.uint8:
        raise ValueError(f"compressed: {pixels.dtype} pixels, only 8-bit images are supported")
    if pixels.shape[:2] != declared:  # the header we checked is not the one OpenCV decoded
        raise ValueError(f"compressed: decoded {pixels.shape[1]}x{pixels.shape[0]}, the header said "
                         f"{declared[1]}x{declared[0]}")
    if pixels.ndim == 2:
        return pixels[:, :, None], "mono8"
    # OpenCV hands back the bytes in the order they were packed: BGR unless the publisher says it packed
    # RGB (image_transport's format "<encoding>; <png|jpeg> compressed <packed encoding>")
    packed_rgb = msg.format.strip().endswith(("compressed rgb8", "compressed rgba8"))
    if pixels.shape[2] == 3:
        return pixels, "rgb8" if packed_rgb else "bgr8"
    if pixels.shape[2] == 4:
        return pixels, "rgba8" if packed_rgb else "bgra8"
    raise ValueError(f"compressed: {pixels.shape[2]} channels decoded, expected 1, 3 or 4")
