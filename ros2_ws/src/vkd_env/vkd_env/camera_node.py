"""``camera_node``: publishes the frames of an OpenCV source like a camera driver.

``ros2 run vkd_env camera_node --ros-args -p source:=<video file | image folder | /dev/videoN | N>``

* ``source``: a video file (anything OpenCV's FFmpeg reads), a folder of images (its ``.png``,
  ``.jpg``, ``.jpeg`` and ``.bmp`` files in sorted name order), a V4L2 device ``/dev/videoN`` or a
  camera index ``N``. It is opened and its first frame read at start: a source that does not exist,
  does not open or yields no frame is refused with one line naming it and the fix, exit code 2.
* ``image_topic`` (default ``vkd/image``, ``sensor_msgs/Image``): one message per frame in
  ``encoding`` (``bgr8`` as OpenCV reads, ``rgb8`` or ``mono8``); with ``compressed:=true`` also
  ``<image_topic>/compressed`` (``sensor_msgs/CompressedImage``, ``compression`` png or jpeg). QoS
  ``OBS_QOS`` (reliable, transient local, depth 1), as env_node's frames: a late subscriber still
  gets the newest frame, and one slower than the source gets the newest, not every frame.
* ``header.frame_id`` is ``vkd/camera/<pass>/<k>``: ``pass`` counts the passes over the source
  (``loop:=true`` starts it again at its end), ``k`` the frames published in the pass, so a head that
  parses ``vkd/<env>/<episode>/<t>`` starts a new frame stack at each pass. ``header.stamp`` comes
  from the node's clock, strictly increasing.
* Pacing: ``rate_hz`` frames per second; ``0`` publishes as fast as the source is read (a device
  paces itself; a file is read at up to ~1000 frames/s, which floods a slow subscriber: it then sees
  only the newest frames). Before the first frame it waits up to ``wait_for_subscriber_s`` for
  ``subscribers`` subscribers of the frames (default 1), and ``SUBSCRIBER_GRACE_S`` more once one is seen (DDS matches the two
  directions of a pair separately: a frame sent before the subscriber matched this writer is lost).
* ``loop:=false`` (default): after the last frame it waits (bounded) until every reliable subscriber
  has acknowledged the frames, then exits 0. A video file ends at its first frame that does not read;
  an unreadable image in a folder, or a failed read from a device, is counted, skipped (that tick
  publishes nothing) and warned about once; a device ends after ``MAX_FAILED_READS`` failed reads in
  a row, and a pass that publishes nothing ends the source in loop mode too.
* ``/diagnostics`` (1 Hz, ``vkd/camera_node``): frames published, unreadable frames, pass, fps
  (measured), the source's own fps (video files), end of source.

SIGINT and SIGTERM stop it cleanly: exit code 0, no traceback. ``docs/cameras.md`` has examples.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.exceptions import InvalidTopicNameException
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CompressedImage, Image

from vkd_env.errors import VkdError
from vkd_env.images import COMPRESSIONS, frame_to_compressed, frame_to_image
from vkd_env.spin import check_parameter_names, declare_checked, linger, publish_status, run_node, serve_until_done
from vkd_env.topics import COMPRESSED_SUFFIX, IMAGE_TOPIC, OBS_QOS

os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # FFmpeg quiet: a bad source is reported in one line

#: File name endings an image folder is read for (case-insensitive), in sorted name order.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")
#: A device that fails this many reads in a row has ended.
MAX_FAILED_READS = 50
#: After the first subscriber is discovered: how long it gets to match this writer before frame 0.
SUBSCRIBER_GRACE_S = 0.5
#: rate_hz 0: the timer period (s) of "as fast as the source is read".
FASTEST_PERIOD_S = 0.001
SOURCE_FIX = ("pass -p source:= a video file, a folder of images (png/jpg/jpeg/bmp), a camera device /dev/videoN "
              "or a camera index N")
CHOICES = {"encoding": ("bgr8", "rgb8", "mono8"), "compression": COMPRESSIONS}
# (name, default, description, limits): read-only, fixed at start
PARAMETERS = (
    ("source", "", "video file, image folder, /dev/videoN or camera index N (required)", {}),
    ("image_topic", IMAGE_TOPIC, "topic of the frames (sensor_msgs/Image); compressed: <image_topic>/compressed", {}),
    ("encoding", "bgr8", "encoding of the published frames (bgr8 is what OpenCV reads)",
     dict(choices=CHOICES["encoding"])),
    ("compressed", False, "also publish each frame compressed on <image_topic>/compressed", {}),
    ("compression", "png", "compressed:=true: png (lossless) or jpeg", dict(choices=CHOICES["compression"])),
    ("rate_hz", 30.0, "frames per second (0 = as fast as the source is read)", dict(low=0.0, high=10000.0)),
    ("loop", False, "at the end of the source start it again (pass + 1); false: exit 0 after the last frame", {}),
    ("wait_for_subscriber_s", 5.0, "before the first frame, wait up to this long for `subscribers` subscribers of "
     "the frames (s)", dict(low=0.0, high=3600.0)),
    ("subscribers", 1, "how many subscribers (raw and compressed together) to wait for before the first frame",
     dict(low=1, high=1000)),
)


# ------------------------------------------------------------------------------ sources (no ROS)
class UnreadableFrame(Exception):
    """One frame of the source could not be read; the next one may be fine."""


def _cv2():
    import cv2

    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)  # our errors say it in one line
    return cv2


class FolderSource:
    """The image files of a folder, sorted by name, read as BGR (``cv2.IMREAD_COLOR``)."""

    kind = "folder"
    fps = 0.0

    def __init__(self, folder: Path) -> None:
        self.cv2 = _cv2()
        self.files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file())
        if not self.files:
            raise VkdError(f"source {str(folder)!r} is a folder without image files ({'/'.join(IMAGE_EXTENSIONS)})",
                           SOURCE_FIX)
        if not any(self._imread(p) is not None for p in self.files):
            raise VkdError(f"source {str(folder)!r}: none of its {len(self.files)} image files can be read", SOURCE_FIX)
        self.next = 0

    def _imread(self, path: Path) -> np.ndarray | None:
        return self.cv2.imread(str(path), self.cv2.IMREAD_COLOR)

    def read(self) -> np.ndarray | None:
        """The next frame, ``None`` at the end of the pass; ``UnreadableFrame`` for a file that does not decode."""
        if self.next >= len(self.files):
            return None
        path = self.files[self.next]
        self.next += 1
        frame = self._imread(path)
        if frame is None:
            raise UnreadableFrame(f"{path.name} does not decode as an image")
        return frame

    def rewind(self) -> None:
        self.next = 0

    def close(self) -> None:
        pass


class CaptureSource:
    """A ``cv2.VideoCapture``: a video file (ends at its first failed read) or a camera (retried)."""

    def __init__(self, spec: str | int, device: bool) -> None:
        self.cv2 = _cv2()
        self.spec, self.device = spec, device
        self.kind = "device" if device else "video"
        self.failed_in_a_row = 0
        self.cap = self._open()
        if not self.cap.isOpened():
            what = "a camera device that cannot be opened (missing, busy or no permission)" if device else \
                "not a video OpenCV can open"
            raise VkdError(f"source {str(spec)!r} is {what}", SOURCE_FIX)
        ok = any(self.cap.read()[0] for _ in range(10 if device else 1))  # a camera may need a few to start
        if not ok:
            self.cap.release()
            raise VkdError(f"source {str(spec)!r} opened but gave no frame", SOURCE_FIX)
        self.fps = float(self.cap.get(self.cv2.CAP_PROP_FPS) or 0.0)
        if not device:
            self.rewind()  # the probe read frame 0: start the file again

    def _open(self):
        if self.device:
            return self.cv2.VideoCapture(self.spec, self.cv2.CAP_V4L2)
        return self.cv2.VideoCapture(str(self.spec))

    def read(self) -> np.ndarray | None:
        """The next frame; ``None`` at the end (a file's first failed read, a device's ``MAX_FAILED_READS``-th)."""
        ok, frame = self.cap.read()
        if ok and frame is not None:
            self.failed_in_a_row = 0
            return frame
        if not self.device:
            return None
        self.failed_in_a_row += 1
        if self.failed_in_a_row >= MAX_FAILED_READS:
            return None
        raise UnreadableFrame(f"read {self.failed_in_a_row} in a row failed")

    def rewind(self) -> None:
        """Open the source again (exact for every codec, unlike seeking)."""
        self.cap.release()
        self.cap = self._open()
        self.failed_in_a_row = 0

    def close(self) -> None:
        self.cap.release()


def open_source(spec: str) -> FolderSource | CaptureSource:
    """The source ``spec`` names, opened and its first frame read; ``VkdError`` naming it otherwise.

    Args:
        spec: a camera index ``N``, a device path (``/dev/videoN``), an image folder or a video file.

    Raises:
        VkdError: the source is empty, missing, unopenable or yields no frame.
    """
    if not spec.strip():
        raise VkdError("parameter source='' names no source (camera_node needs one)", SOURCE_FIX)
    if spec.isdigit():
        return CaptureSource(int(spec), device=True)
    path = Path(spec).expanduser()
    if not path.exists():
        raise VkdError(f"source {spec!r} does not exist (no such file, folder or device)", SOURCE_FIX)
    if path.is_dir():
        return FolderSource(path)
    if path.is_char_device():
        return CaptureSource(str(path), device=True)
    return CaptureSource(str(path), device=False)


def to_encoding(bgr: np.ndarray, encoding: str) -> np.ndarray:
    """An OpenCV BGR frame in the published ``encoding`` (bgr8 unchanged, rgb8, mono8)."""
    if encoding == "bgr8":
        return bgr
    cv2 = _cv2()
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB if encoding == "rgb8" else cv2.COLOR_BGR2GRAY)


# ------------------------------------------------------------------------------ node
def _index_as_text(node: Node, name: str) -> None:
    """``-p source:=0`` arrives as an integer (ROS parses the value as YAML): take a camera index as its text."""
    overrides = getattr(node, "_parameter_overrides", {})
    given = overrides.get(name)
    if given is not None and given.type_ == Parameter.Type.INTEGER:
        overrides[name] = Parameter(name, Parameter.Type.STRING, str(given.value))


class CameraNode(Node):
    def __init__(self) -> None:
        super().__init__("camera_node")
        _index_as_text(self, "source")
        p = {name: declare_checked(self, name, default, description, read_only=True, **limits)
             for name, default, description, limits in PARAMETERS}
        check_parameter_names(self)
        if not p["compressed"] and p["compression"] != "png":
            raise VkdError(f"parameter compression={p['compression']!r} has no effect without compressed:=true",
                           "add -p compressed:=true, or leave compression out")
        self.spec, self.encoding, self.loop = p["source"], p["encoding"], bool(p["loop"])
        self.compression = p["compression"] if p["compressed"] else None
        self.rate_hz = float(p["rate_hz"])
        try:
            self.image_pub = self.create_publisher(Image, p["image_topic"], OBS_QOS)
            self.compressed_pub = (self.create_publisher(CompressedImage, p["image_topic"] + COMPRESSED_SUFFIX, OBS_QOS)
                                   if self.compression else None)
        except InvalidTopicNameException:
            raise VkdError(f"parameter image_topic={p['image_topic']!r} is not a valid topic name",
                           "pass -p image_topic:=/some/topic (default vkd/image)") from None
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.source = open_source(self.spec)  # last: nothing after it can fail and leave it open

        self.counts = {"frames": 0, "unreadable": 0}
        self.pass_, self.k, self.done, self.end_of_source = 0, 0, False, False
        self._last_stamp = 0
        self._warned = False
        self._start_after: float | None = None  # when frame 0 may go (set once a subscriber is seen)
        self._wait_deadline = time.monotonic() + float(p["wait_for_subscriber_s"])
        self.subscribers = int(p["subscribers"])
        self._diag_t, self._diag_frames = time.monotonic(), 0
        self.create_timer(1.0 / self.rate_hz if self.rate_hz > 0 else FASTEST_PERIOD_S, self._on_tick)
        self.create_timer(1.0, self._publish_diagnostics)
        pace = f"{self.rate_hz:g} Hz" if self.rate_hz > 0 else "as fast as read"
        self.get_logger().info(f"publishing {self.source.kind} {self.spec!r} on {self.image_pub.topic_name} as "
                               f"{self.encoding}{f' (+ {self.compression})' if self.compression else ''}, {pace}, "
                               f"{'looping' if self.loop else 'once'}")

    def _ready(self) -> bool:
        """Frame 0 waits for a subscriber (bounded by wait_for_subscriber_s), then SUBSCRIBER_GRACE_S."""
        now = time.monotonic()
        if self._start_after is None:
            pubs = [self.image_pub] + ([self.compressed_pub] if self.compressed_pub else [])
            if sum(pub.get_subscription_count() for pub in pubs) >= self.subscribers:
                self._start_after = now + SUBSCRIBER_GRACE_S
            elif now >= self._wait_deadline:
                self._start_after = now
                self.get_logger().info("no subscriber discovered within wait_for_subscriber_s: publishing anyway")
            else:
                return False
        return now >= self._start_after

    def _new_stamp(self) -> int:
        ns = max(self.get_clock().now().nanoseconds, self._last_stamp + 1)
        self._last_stamp = ns
        return ns

    def _on_tick(self) -> None:
        if self.done or not self._ready():
            return
        try:
            bgr = self.source.read()
        except UnreadableFrame as error:
            self.counts["unreadable"] += 1
            if not self._warned:
                self._warned = True
                self.get_logger().warning(f"skipped an unreadable frame of {self.spec!r} ({error}); further ones are "
                                          "counted on /diagnostics (unreadable)")
            return
        if bgr is None:
            self._end_of_pass()
            return
        self._publish(to_encoding(bgr, self.encoding))

    def _publish(self, frame: np.ndarray) -> None:
        stamp, frame_id = self._new_stamp(), f"vkd/camera/{self.pass_}/{self.k}"
        self.image_pub.publish(frame_to_image(frame, self.encoding, stamp, frame_id))
        if self.compressed_pub is not None:
            packed = frame_to_compressed(frame, self.encoding, stamp, frame_id, fmt=self.compression)
            self.compressed_pub.publish(packed)
        self.counts["frames"] += 1
        self.k += 1

    def _end_of_pass(self) -> None:
        if self.loop and self.k > 0:
            self.source.rewind()
            self.pass_, self.k = self.pass_ + 1, 0
            return
        if self.loop:
            self.get_logger().warning(f"a whole pass over {self.spec!r} gave no frame: stopping")
        self.end_of_source = self.done = True
        self.get_logger().info(f"end of {self.spec!r}: {self.counts['frames']} frames published in "
                               f"{self.pass_ + 1} pass(es)")

    def linger(self, stop) -> None:
        """After the last frame: final diagnostics, then wait (bounded) until every reliable subscriber
        has acknowledged the frames and those diagnostics (a monitor sees the end of the source)."""
        self._publish_diagnostics()
        linger(self, [pub for pub in (self.image_pub, self.compressed_pub, self.diag_pub) if pub is not None], stop,
               spin_s=0.5)

    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        fps = (self.counts["frames"] - self._diag_frames) / max(now - self._diag_t, 1e-9)
        self._diag_t, self._diag_frames = now, self.counts["frames"]
        values = {"frames": str(self.counts["frames"]), "unreadable": str(self.counts["unreadable"]),
                  "pass": str(self.pass_), "fps": f"{fps:.1f}", "source_fps": f"{self.source.fps:g}",
                  "end_of_source": str(self.end_of_source).lower(), "source": str(self.spec), "kind": self.source.kind,
                  "encoding": self.encoding, "rate_hz": f"{self.rate_hz:g}"}
        unreadable = self.counts["unreadable"]
        level = DiagnosticStatus.WARN if unreadable else DiagnosticStatus.OK
        publish_status(self, self.diag_pub, "vkd/camera_node", level,
                       f"{unreadable} unreadable frames" if unreadable else "ok", values)

    def close(self) -> None:
        self.source.close()


def main(args: list[str] | None = None) -> int:
    return run_node("camera_node", CameraNode, args, serve_until_done)


if __name__ == "__main__":
    sys.exit(main())
