"""env_node publishing camera-like frames (``publish:=frames|both``, ``frame_format``, ``compressed``) as a real
process, driven by a real rclpy client that answers each frame with an action computed from its bytes.

Per step: the frame is the in-process env's (``obs[-1]`` for mono8, gymnasium's full-size render for rgb8,
the PNG decoding to the same bytes), its stamp is the pending step's (in ``both`` mode the stacked
observation's too), exactly one step follows each valid action, and a resend is the same frame with the
same stamp. Bad values of the new parameters are refused by name with exit code 2.
"""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from sensor_msgs.msg import CompressedImage, Image

from rosclient import Client
from vkd_env.envs import PixelEnv
from vkd_env.images import compressed_to_array, image_to_array
from vkd_env.topics import COMPRESSED_SUFFIX, IMAGE_TOPIC, OBS_SUB_QOS, image_to_observation, stamp_to_ns

pytestmark = [pytest.mark.ros, pytest.mark.slow]

ROS2 = str(Path(sys.executable).parent / "ros2")
COMPRESSED = IMAGE_TOPIC + COMPRESSED_SUFFIX
RESEND_AT = 3  # the step whose frame is left unanswered until env_node has sent it again


class FrameClient(Client):
    """A test client that also keeps every frame message (raw and compressed), resent copies included."""

    def __init__(self) -> None:
        super().__init__("vkd_test_frames")
        self.received: dict[str, list] = {IMAGE_TOPIC: [], COMPRESSED: []}
        self.node.create_subscription(Image, IMAGE_TOPIC, self.received[IMAGE_TOPIC].append, OBS_SUB_QOS)
        self.node.create_subscription(CompressedImage, COMPRESSED, self.received[COMPRESSED].append, OBS_SUB_QOS)

    def unique(self, topic: str) -> list:
        """The first copy of each stamp, in arrival order."""
        seen, out = set(), []
        for msg in self.received[topic]:
            stamp = stamp_to_ns(msg.header.stamp)
            if stamp not in seen:
                seen.add(stamp)
                out.append(msg)
        return out

    def copies_on(self, topic: str, stamp: int) -> list:
        return [m for m in self.received[topic] if stamp_to_ns(m.header.stamp) == stamp]

    def stacked(self, stamp: int) -> list:
        return [m for m in self.observations if stamp_to_ns(m.header.stamp) == stamp]


@pytest.fixture
def client():
    c = FrameClient()
    yield c
    c.close()


def start_env_node(procs, *params: str):
    args = [ROS2, "run", "vkd_env", "env_node", "--ros-args", "-p", "resend_s:=1.0", "-p", "episodes:=2"]
    for p in params:
        args += ["-p", p]
    return procs.start(args)


def same_message(a, b) -> bool:
    return (a.header.stamp == b.header.stamp and a.header.frame_id == b.header.frame_id
            and bytes(a.data) == bytes(b.data))


def check_frame(client: FrameClient, msg: Image, want: np.ndarray, fmt: str, frame_id: str, compressed: bool,
                stacked: np.ndarray | None, compression: str = "png") -> None:
    """(i) the frame (and its PNG, and in ``both`` mode the stacked observation) is the env's (a JPEG:
    close to it, and really a JPEG); (ii) one stamp."""
    stamp = stamp_to_ns(msg.header.stamp)
    assert (msg.encoding, msg.header.frame_id) == (fmt, frame_id)
    pixels, _ = image_to_array(msg)
    np.testing.assert_array_equal(pixels[:, :, 0] if fmt == "mono8" else pixels, want, err_msg=frame_id)
    if compressed:
        client.spin_until(lambda: client.copies_on(COMPRESSED, stamp), timeout=10, what=f"the PNG of {frame_id}")
        png = client.copies_on(COMPRESSED, stamp)[0]
        decoded, _ = compressed_to_array(png)
        unpacked = decoded[:, :, 0] if fmt == "mono8" else decoded[:, :, ::-1]  # colour PNGs hold BGR
        if compression == "png":
            np.testing.assert_array_equal(unpacked, want, err_msg=frame_id)
        else:  # lossy: the same picture within a few grey levels on average, and not by accident the raw bytes
            assert bytes(png.data[:3]) == b"\xff\xd8\xff", frame_id  # a JPEG's start-of-image marker
            error = np.abs(unpacked.astype(np.int16) - want.astype(np.int16))
            assert error.mean() < 2.0 and unpacked.shape == want.shape, (frame_id, error.mean())
        assert png.header.frame_id == frame_id and png.format.startswith(fmt)
        assert f"; {compression} compressed" in png.format, png.format
    if stacked is not None:
        client.spin_until(lambda: client.stacked(stamp), timeout=10, what=f"the stacked observation of {frame_id}")
        obs_msg = client.stacked(stamp)[0]
        assert obs_msg.header.frame_id == frame_id
        np.testing.assert_array_equal(image_to_observation(obs_msg), stacked, err_msg=frame_id)


def check_resend(client: FrameClient, msg: Image, compressed: bool, stacked: bool) -> None:
    """(iv) left unanswered, the frame is sent again: same stamp, same bytes, on every topic of the step."""
    stamp = stamp_to_ns(msg.header.stamp)
    topics = [IMAGE_TOPIC] + [COMPRESSED] * compressed
    client.spin_until(lambda: all(len(client.copies_on(t, stamp)) >= 2 for t in topics)
                      and (not stacked or client.copies[stamp] >= 2), timeout=10, what=f"a resend of frame {stamp}")
    for t in topics:
        first, *again = client.copies_on(t, stamp)
        assert all(same_message(first, m) for m in again), t
    if stacked:
        first, *again = client.stacked(stamp)
        assert all(same_message(first, m) for m in again)


def drive(procs, client: FrameClient, env: str, fmt: str, publish: str = "frames", compressed: bool = False,
          cut_at: int | None = None, seed: int = 4, compression: str = "png") -> None:
    """Run env_node's 2 episodes against the in-process env, answering each frame from its bytes.

    ``cut_at``: end each episode with /vkd/reset after this many steps (Acrobot runs 500 otherwise).
    """
    from std_srvs.srv import Trigger

    params = [f"env:={env}", f"seed:={seed}", f"publish:={publish}", f"frame_format:={fmt}"]
    node = start_env_node(procs, *params, *(["compressed:=true", f"compression:={compression}"] if compressed else []))
    ref = PixelEnv(env) if fmt == "mono8" else PixelEnv(env, renderer="gymnasium", render_mode="rgb_array")
    obs, _ = ref.reset(seed=seed)
    reset = client.node.create_client(Trigger, "/vkd/reset") if cut_at else None
    n_actions = int(ref.action_space.n)
    episode, t, answered, frames_seen = 0, 0, 0, 1
    client.spin_until(lambda: client.unique(IMAGE_TOPIC), what="the first frame")
    while True:
        msg = client.unique(IMAGE_TOPIC)[-1]
        want = obs[-1] if fmt == "mono8" else ref.render()
        check_frame(client, msg, want, fmt, f"vkd/{env}/{episode}/{t}", compressed,
                    obs if publish == "both" else None, compression)
        if answered == RESEND_AT:
            check_resend(client, msg, compressed, stacked=publish == "both")
        if cut_at and t == cut_at:  # abandon the episode: the node starts the next one (or finishes)
            assert reset.wait_for_service(timeout_sec=10)
            future = reset.call_async(Trigger.Request())
            client.spin_until(future.done, what="the reset answer")
            done = True
        else:
            action = zlib.crc32(bytes(msg.data)) % n_actions  # depends on the frame: a wrong frame shows
            client.answer(msg, action)  # (ii) the answer carries the frame's stamp: the pending one
            answered += 1
            obs, _, terminated, truncated, _ = ref.step(action)
            t += 1
            done = terminated or truncated
        if done:
            episode, t = episode + 1, 0
            if episode == 2:
                break
            obs, _ = ref.reset(seed=seed + episode)
        frames_seen += 1
        client.spin_until(lambda: len(client.unique(IMAGE_TOPIC)) >= frames_seen, what=f"frame {frames_seen}")
        client.spin(0.01)
        assert len(client.unique(IMAGE_TOPIC)) == frames_seen  # (iii) one step per valid action, never more
    client.spin_until(lambda: len(client.episodes) == 2, what="both episodes reported")
    client.spin_until(lambda: client.diagnostics.get("vkd/env_node", {}).get("steps") == str(answered), timeout=10,
                      what=f"diagnostics counting {answered} steps")  # (iii) on the node's side too
    d = client.diagnostics["vkd/env_node"]
    assert (d["stale"], d["duplicate"], d["publish"], d["frame_format"]) == ("0", "0", publish, fmt), d
    assert node.wait(timeout=20) == 0, procs.log(node)
    stamps = [stamp_to_ns(m.header.stamp) for m in client.unique(IMAGE_TOPIC)]
    assert len(stamps) == frames_seen and stamps == sorted(set(stamps))  # one frame per step, increasing stamps
    if publish == "frames":
        assert client.observations == []  # frames only: nothing on the stacked topic
    if not compressed:
        assert client.received[COMPRESSED] == []


def test_frames_mono8_are_the_envs_newest_grey_frame_in_lockstep(procs, client):
    drive(procs, client, "cartpole", "mono8")


def test_frames_rgb8_are_gymnasiums_full_size_render_in_lockstep(procs, client):
    drive(procs, client, "cartpole", "rgb8")


def test_both_publishes_the_stacked_observation_and_its_frame_with_one_stamp(procs, client):
    drive(procs, client, "cartpole", "mono8", publish="both")


def test_compressed_frames_are_the_lossless_png_of_the_raw_frame(procs, client):
    drive(procs, client, "acrobot", "rgb8", compressed=True, cut_at=12)


def test_compressed_jpeg_frames_are_jpegs_close_to_the_raw_frame(procs, client):
    drive(procs, client, "acrobot", "rgb8", compressed=True, cut_at=6, compression="jpeg")


@pytest.mark.parametrize("arg,name", [("publish:=video", "publish"), ("frame_format:=bgr8", "frame_format"),
                                      ("compressed:=maybe", "compressed"), ("compression:=gif", "compression"),
                                      ("compressed:=true", "compressed"), ("frame_format:=rgb8", "frame_format"),
                                      ("compression:=jpeg", "compression")])
def test_a_bad_frame_parameter_is_refused_by_name_with_exit_code_2(arg, name):
    """The last three are legal values that do nothing with the default publish:=stacked (or, compression,
    without compressed:=true)."""
    run = subprocess.run([ROS2, "run", "vkd_env", "env_node", "--ros-args", "-p", arg], capture_output=True, text=True,
                         timeout=60, stdin=subprocess.DEVNULL)
    out = run.stdout + run.stderr
    lines = [line for line in out.splitlines() if line.strip()]
    assert run.returncode == 2, out
    assert len(lines) == 1 and lines[0].startswith(f"env_node: error: parameter {name}="), out


@pytest.mark.parametrize("sig,burst", [(signal.SIGINT, 1), (signal.SIGTERM, 1), (signal.SIGINT, 3)],
                         ids=["SIGINT", "SIGTERM", "3xSIGINT"])
def test_a_signal_at_any_moment_while_publishing_ends_env_node_cleanly(procs, client, sig, burst):
    """Realtime at 500 Hz with full-size frames, their PNGs and the stacks: a publish is nearly always
    under way when the signal lands (rclpy's own handlers then printed a FATAL line)."""
    node = start_env_node(procs, "env:=cartpole", "mode:=realtime", "rate_hz:=500.0", "publish:=both",
                          "frame_format:=rgb8", "compressed:=true", "episodes:=0")
    client.spin_until(lambda: len(client.unique(IMAGE_TOPIC)) >= 5, timeout=60, what="frames flowing")
    time.sleep(random.uniform(0.0, 0.3))
    for k in range(burst):
        os.killpg(node.pid, sig)  # the whole group, as a terminal's Ctrl-C
        if k < burst - 1:
            time.sleep(0.05)
    code = node.wait(timeout=20)
    out = procs.log(node)
    assert code == 0, out[-3000:]
    for bad in ("Traceback", "FATAL", "KeyboardInterrupt", "ExternalShutdown"):
        assert bad not in out, (bad, out[-3000:])
