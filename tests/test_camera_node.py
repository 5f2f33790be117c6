"""camera_node as a real process: frames from an image folder and a video file (both written here from env
renders) arrive in order with the source's bytes, frame ids ``vkd/camera/<pass>/<k>`` and strictly increasing
stamps; ``loop`` starts pass + 1, once-mode exits 0 after the last frame, ``rate_hz`` paces (within a factor
2: the machine is shared), unreadable images are counted and skipped, bad sources are refused in one line
with exit code 2, and a signal ends it cleanly."""
from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from sensor_msgs.msg import CompressedImage, Image

from rosclient import Client
from vkd_env.envs import PixelEnv
from vkd_env.images import compressed_to_array, image_to_array
from vkd_env.topics import COMPRESSED_SUFFIX, IMAGE_TOPIC, OBS_SUB_QOS, stamp_to_ns

pytestmark = [pytest.mark.ros, pytest.mark.slow]

ROS2 = str(Path(sys.executable).parent / "ros2")
COMPRESSED = IMAGE_TOPIC + COMPRESSED_SUFFIX


class CameraClient(Client):
    """A test client that keeps every frame camera_node publishes (raw and compressed)."""

    def __init__(self) -> None:
        super().__init__("vkd_test_camera")
        self.frames: list[Image] = []
        self.packed: list[CompressedImage] = []
        self.node.create_subscription(Image, IMAGE_TOPIC, self.frames.append, OBS_SUB_QOS)
        self.node.create_subscription(CompressedImage, COMPRESSED, self.packed.append, OBS_SUB_QOS)

    def camera(self) -> dict:
        return self.diagnostics.get("vkd/camera_node", {})


@pytest.fixture
def client():
    c = CameraClient()
    yield c
    c.close()


def renders(n: int, env: str = "cartpole") -> list[np.ndarray]:
    """``n`` full-size RGB renders of a moving episode (gymnasium's renderer)."""
    e = PixelEnv(env, renderer="gymnasium", render_mode="rgb_array")
    e.reset(seed=2)
    out = [e.render()]
    for t in range(n - 1):
        e.step(t % 2)
        out.append(e.render())
    return out


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """8 PNGs of cartpole renders (BGR on disk, as OpenCV writes), 2 broken images and a text file between them."""
    path = tmp_path_factory.mktemp("frames")
    rgb = renders(8)
    for k, frame in enumerate(rgb):
        assert cv2.imwrite(str(path / f"{k:03d}.png"), frame[:, :, ::-1])
    (path / "002_broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    (path / "005_broken.jpg").write_bytes(b"\xff\xd8 nor this")
    (path / "notes.txt").write_text("not an image")
    return path, rgb


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """A 10-frame MJPG video of acrobot renders, and the frames ``cv2.VideoCapture`` itself reads back from it."""
    path = tmp_path_factory.mktemp("video") / "acrobot.avi"
    frames = renders(10, "acrobot")
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (500, 500))
    for frame in frames:
        writer.write(frame[:, :, ::-1])
    writer.release()
    cap = cv2.VideoCapture(str(path))
    back = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        back.append(frame)
    cap.release()
    assert len(back) == 10
    return path, back


def start(procs, source, *params: str):
    args = [ROS2, "run", "vkd_env", "camera_node", "--ros-args", "-p", f"source:={source}"]
    for p in params:
        args += ["-p", p]
    return procs.start(args)


def check_ids_and_stamps(frames: list, passes: list[int]) -> None:
    """Frame ids ``vkd/camera/<pass>/<k>`` for these pass lengths, stamps strictly increasing."""
    want = [f"vkd/camera/{p}/{k}" for p, n in enumerate(passes) for k in range(n)]
    assert [m.header.frame_id for m in frames] == want
    stamps = [stamp_to_ns(m.header.stamp) for m in frames]
    assert all(a < b for a, b in zip(stamps, stamps[1:])), stamps


def test_an_image_folder_once_gives_every_frame_exactly_in_order_paced_then_exits_0(procs, client, folder):
    path, rgb = folder
    node = start(procs, path, "encoding:=rgb8", "compressed:=true", "rate_hz:=10.0")
    client.spin_until(lambda: node.poll() is not None and len(client.frames) >= 8, timeout=30,
                      what="8 frames and the node's exit")
    out = procs.log(node)
    assert node.returncode == 0, out
    client.spin(0.2)
    assert len(client.frames) == len(client.packed) == 8, out  # once: no frame twice, none after the last
    check_ids_and_stamps(client.frames, [8])
    for k, (msg, packed) in enumerate(zip(client.frames, client.packed)):
        pixels, encoding = image_to_array(msg)
        assert encoding == "rgb8"
        np.testing.assert_array_equal(pixels, rgb[k], err_msg=f"frame {k}")
        decoded, _ = compressed_to_array(packed)  # the PNG: lossless, BGR as image_transport packs colour
        np.testing.assert_array_equal(decoded[:, :, ::-1], rgb[k], err_msg=f"PNG {k}")
        assert packed.header == msg.header
    stamps = [stamp_to_ns(m.header.stamp) for m in client.frames]
    span, ticks = (stamps[-1] - stamps[0]) / 1e9, 7 + 2  # 7 gaps, and a tick for each broken image skipped
    assert ticks / 10.0 / 2 <= span <= ticks / 10.0 * 2, span
    assert out.count("skipped an unreadable frame") == 1, out  # counted, skipped, warned once
    d = client.camera()
    assert (d["frames"], d["unreadable"], d["end_of_source"], d["kind"]) == ("8", "2", "true", "folder"), d


def test_a_looping_video_restarts_with_the_next_pass_and_stops_cleanly_on_sigint(procs, client, video):
    path, back = video
    node = start(procs, path, "encoding:=mono8", "loop:=true", "rate_hz:=40.0", "compressed:=true",
                 "compression:=jpeg")
    client.spin_until(lambda: len(client.frames) >= 21, timeout=30, what="two passes and the start of a third")
    node.send_signal(signal.SIGINT)
    out = procs.output(node, timeout=20)
    assert node.returncode == 0 and "Traceback" not in out, out
    frames = client.frames[:21]
    check_ids_and_stamps(frames, [10, 10, 1])
    for k, msg in enumerate(frames):  # what VideoCapture reads from the file, pass after pass
        pixels, encoding = image_to_array(msg)
        assert (encoding, pixels.shape) == ("mono8", (500, 500, 1))
        want = cv2.cvtColor(back[k % 10], cv2.COLOR_BGR2GRAY)
        np.testing.assert_array_equal(pixels[:, :, 0], want, err_msg=msg.header.frame_id)
    jpeg = {m.header.frame_id: m for m in client.packed}
    decoded, _ = compressed_to_array(jpeg["vkd/camera/1/3"])  # lossy: close, not equal
    assert jpeg["vkd/camera/1/3"].format == "mono8; jpeg compressed mono8"
    assert np.abs(decoded[:, :, 0].astype(int) - cv2.cvtColor(back[3], cv2.COLOR_BGR2GRAY)).mean() < 4
    client.spin_until(lambda: client.camera().get("source_fps") == "25", timeout=5, what="diagnostics")


def test_a_looping_folder_skips_its_broken_images_each_pass_and_stops_cleanly_on_sigterm(procs, client, folder):
    path, rgb = folder
    node = start(procs, path, "loop:=true", "rate_hz:=20.0")  # bgr8: as OpenCV reads the PNGs
    client.spin_until(lambda: len(client.frames) >= 17, timeout=30, what="two passes and the start of a third")
    node.send_signal(signal.SIGTERM)
    out = procs.output(node, timeout=20)
    assert node.returncode == 0 and "Traceback" not in out, out
    check_ids_and_stamps(client.frames[:17], [8, 8, 1])
    for k, msg in enumerate(client.frames[:17]):
        np.testing.assert_array_equal(image_to_array(msg)[0], rgb[k % 8][:, :, ::-1], err_msg=msg.header.frame_id)
    assert out.count("skipped an unreadable frame") == 1, out


@pytest.mark.parametrize("kind", ["missing file", "unreadable video", "empty folder", "unopenable device",
                                  "missing device", "no source"])
def test_a_bad_source_is_refused_in_one_line_with_exit_code_2(kind, tmp_path):
    junk = tmp_path / "junk.mp4"
    junk.write_text("not a video")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.txt").write_text("no images here")
    source = {"missing file": str(tmp_path / "nope.mp4"), "unreadable video": str(junk),
              "empty folder": str(tmp_path / "empty"), "unopenable device": "7", "missing device": "/dev/video77",
              "no source": None}[kind]
    cmd = [ROS2, "run", "vkd_env", "camera_node"]
    cmd += [] if source is None else ["--ros-args", "-p", f"source:={source}"]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    out = run.stdout + run.stderr
    lines = [line for line in out.splitlines() if line.strip()]
    assert run.returncode == 2, out
    assert len(lines) == 1 and lines[0].startswith("camera_node: error: ") and "fix: " in lines[0], out
    assert f"source {source!r}" in lines[0] if source else "parameter source=''" in lines[0], out


def test_camera_node_on_a_video_drives_a_head_frame_by_frame(procs, client, video, tmp_path):
    """The deploy-onto-a-camera route: camera_node plays the video, head_node (input:=frames) answers
    every frame, and each answer equals the in-process policy on the stack of the frames OpenCV itself
    decodes from that file (MJPG is lossy: the reference reads the same file, not the renders)."""
    import os

    from sensor_msgs.msg import Joy

    from models import make_models
    from vkd_env.contract import stack_frames
    from vkd_env.topics import ACTION_QOS, ACTION_TOPIC
    from vkd_policy import load_policy

    path, back = video
    home = make_models(tmp_path, env="acrobot", heads=())
    teacher = home / "models/teachers/acrobot_seed0.pt"
    policy = load_policy(teacher)
    want = policy.logits(stack_frames(back, policy.contract, encoding="bgr8"))
    assert len(set(want.argmax(axis=1).tolist())) >= 2 or np.ptp(want, axis=0).max() > 1e-3  # frames matter
    answers: dict[int, Joy] = {}
    client.node.create_subscription(Joy, ACTION_TOPIC, lambda m: answers.setdefault(stamp_to_ns(m.header.stamp), m),
                                    ACTION_QOS)
    head = procs.start([ROS2, "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=teacher", "-p", "env:=acrobot",
                        "-p", "input:=frames", "-p", "image_transport:=raw"], env=dict(os.environ, VKD_HOME=str(home)))
    client.spin_until(lambda: client.node.count_publishers(ACTION_TOPIC) >= 1
                      and client.node.count_subscribers(IMAGE_TOPIC) >= 2, timeout=60, what="head_node up")
    node = start(procs, path, "rate_hz:=10.0", "subscribers:=2")  # the head and this client: neither misses frame 0
    client.spin_until(lambda: node.poll() is not None and len(answers) >= len(back), timeout=60,
                      what=f"{len(back)} answers")
    assert node.returncode == 0, procs.log(node)
    client.spin(0.5)
    # one answer per frame, in the frames' order (stamps strictly increase; this listener may have matched
    # the camera later than the head did, so the answers, not its own copies of the frames, are counted)
    stamps = sorted(answers)
    assert len(stamps) == len(back), (len(stamps), procs.log(node)[-2000:])
    for k, stamp in enumerate(stamps):
        got = np.asarray(answers[stamp].axes)
        np.testing.assert_allclose(got, want[k], rtol=0, atol=1e-5, err_msg=f"frame {k}")
        assert list(answers[stamp].buttons) == [int(want[k].argmax())]
    head.send_signal(signal.SIGINT)
    assert head.wait(timeout=20) == 0
