"""head_node's frames input (``input:=frames``) as a real process over Fast DDS.

One head_node serves the module: a test client publishes one frame, waits for its answer, then the
next. Every answer is compared, step by step, with the in-process policy on the env's own stacked
observation (the test teacher: its action follows the frames and it sees frame differences, so a
wrong, stale or doubled frame changes the logits). Also: each stack restart gives a freshly padded
stack and moves its counter, a resend is answered but not pushed, malformed frames are counted by
kind and answered never, and signals at any moment end the node cleanly.
"""
from __future__ import annotations

import os
import random
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CompressedImage, Image, Joy
from std_srvs.srv import Trigger

from conftest import Processes, wait_for
from models import make_models
from rosclient import Client
from vkd_env.images import frame_to_compressed, frame_to_image
from vkd_env.topics import ACTION_QOS, ACTION_TOPIC, COMPRESSED_SUFFIX, IMAGE_TOPIC, stamp_to_ns

pytestmark = [pytest.mark.ros, pytest.mark.slow]

BIN = Path(sys.executable).parent
ROS2 = str(BIN / "ros2")
STEPS = 60
DT_NS = 20_000_000  # 50 Hz, well inside stack_timeout_s
ATOL = 1e-5
#: A writer that keeps every frame of an unpaced burst until the head has read it (transient local:
#: the head's reader asks for it).
FRAME_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)


# ---------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def home(tmp_path_factory):
    return make_models(tmp_path_factory.mktemp("home"), heads=())  # the test teacher (no head to fit)


@pytest.fixture(scope="module")
def policy(home):
    from vkd_policy.policy import load_policy

    return load_policy(home / "models/teachers/cartpole_seed0.pt", expect_head="teacher", expect_actions=2)


@pytest.fixture(scope="module")
def episode(policy):
    """One CartPole episode played in process: (full-size RGB render, the env's stacked obs, logits) per step."""
    from vkd_env.envs import PixelEnv

    env = PixelEnv("cartpole", renderer="gymnasium", render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    steps = []
    for _ in range(STEPS):
        rgb = env.render()
        assert np.array_equal(policy.contract.frame(rgb, "rgb8"), obs[-1])  # the render is the frame the env saw
        logits = policy.logits(obs)[0]
        steps.append((rgb, obs, logits))
        obs, _, terminated, truncated, _ = env.step(int(np.argmax(logits)))
        if terminated or truncated:
            break
    env.close()
    actions = {int(np.argmax(z)) for _, _, z in steps}
    assert len(steps) >= 50 and actions == {0, 1}, "the episode must be long and use both actions"
    return steps


class FrameClient(Client):
    """Publishes frames to head_node and keeps every answer (by stamp) and every head diagnostics message."""

    def __init__(self):
        super().__init__("vkd_test_frames")
        self.raw = self.node.create_publisher(Image, IMAGE_TOPIC, FRAME_QOS)
        self.compressed = self.node.create_publisher(CompressedImage, IMAGE_TOPIC + COMPRESSED_SUFFIX, FRAME_QOS)
        self.answers: dict[int, list[Joy]] = {}
        self.node.create_subscription(Joy, ACTION_TOPIC, self._on_answer, ACTION_QOS)
        self.head_diags: list[tuple[int, dict]] = []
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_head_diag, 10)
        self.reset_stack = self.node.create_client(Trigger, "/head_node/reset_stack")
        self.stamp = 1_000_000_000_000
        self.episode = 0

    def _on_answer(self, msg: Joy) -> None:
        self.answers.setdefault(stamp_to_ns(msg.header.stamp), []).append(msg)

    def _on_head_diag(self, msg: DiagnosticArray) -> None:
        for s in msg.status:
            if s.name == "vkd/head_node":
                self.head_diags.append((stamp_to_ns(msg.header.stamp), {kv.key: kv.value for kv in s.values}))

    def next_stamp(self, step: int = DT_NS) -> int:
        self.stamp += step
        return self.stamp

    def new_episode(self) -> str:
        self.episode += 1
        return f"vkd/cartpole/{self.episode}"

    def publish(self, msg) -> None:
        (self.compressed if isinstance(msg, CompressedImage) else self.raw).publish(msg)

    def ask(self, msg, timeout: float = 20.0) -> Joy:
        """Publish one frame and wait for its (next) answer."""
        stamp = stamp_to_ns(msg.header.stamp)
        before = len(self.answers.get(stamp, []))
        self.publish(msg)
        self.spin_until(lambda: len(self.answers.get(stamp, [])) > before, timeout, f"an answer to {stamp}")
        return self.answers[stamp][-1]

    def diag_after(self, t_ns: int, timeout: float = 10.0) -> dict:
        """The first head diagnostics published after wall time ``t_ns`` (the head's clock is the system clock)."""
        self.spin_until(lambda: self.head_diags and self.head_diags[-1][0] > t_ns, timeout, "fresh head diagnostics")
        return next(values for stamp, values in self.head_diags if stamp > t_ns)

    def call_reset_stack(self) -> None:
        assert self.reset_stack.wait_for_service(timeout_sec=10)
        future = self.reset_stack.call_async(Trigger.Request())
        self.spin_until(future.done, 10, "the reset_stack response")
        assert future.result().success


@pytest.fixture(scope="module")
def head(home, tmp_path_factory):
    """(client, head_node process, its log) for the module: head:=teacher, input:=frames."""
    procs = Processes(tmp_path_factory.mktemp("head_logs"))
    client = FrameClient()
    node = procs.start([ROS2, "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=teacher",
                        "-p", "input:=frames"], env=dict(os.environ, VKD_HOME=str(home)))
    try:
        client.spin_until(lambda: client.raw.get_subscription_count() and client.compressed.get_subscription_count()
                          and client.node.count_publishers(ACTION_TOPIC), 30, "head_node's subscriptions")
        client.spin_until(lambda: client.head_diags, 30, "head_node's diagnostics")
        assert client.head_diags[-1][1].get("stack_restarts_first") == "0", client.head_diags[-1]
        yield client, node, node.log_path
        assert node.poll() is None, Processes.log(node)[-3000:]
        node.send_signal(signal.SIGINT)
        assert node.wait(timeout=20) == 0
        log = Processes.log(node)
        assert "Traceback" not in log and "FATAL" not in log, log[-3000:]
    finally:
        procs.stop_all()
        client.close()


# ---------------------------------------------------------------------------------- helpers
def as_message(kind: str, rgb: np.ndarray, obs: np.ndarray, stamp: int, frame_id: str):
    """Step ``rgb`` (full-size render; ``obs`` the env's stack) as the message ``kind`` names."""
    if kind == "rgb8":
        return frame_to_image(rgb, "rgb8", stamp, frame_id)
    if kind == "bgr8":
        return frame_to_image(np.ascontiguousarray(rgb[:, :, ::-1]), "bgr8", stamp, frame_id)
    if kind == "mono8":
        return frame_to_image(obs[-1], "mono8", stamp, frame_id)
    return frame_to_compressed(rgb, "rgb8", stamp, frame_id, fmt=kind)


def close(answer: Joy, logits: np.ndarray) -> bool:
    same_logits = np.allclose(np.asarray(answer.axes), logits, rtol=0, atol=ATOL)
    return same_logits and list(answer.buttons) == [int(np.argmax(logits))]


def play(client: FrameClient, episode, steps, kind: str = "rgb8") -> str:
    """Steps ``steps`` of the episode as a new episode; each answer must equal the in-process logits."""
    ep = client.new_episode()
    for t in steps:
        rgb, obs, logits = episode[t]
        answer = client.ask(as_message(kind, rgb, obs, client.next_stamp(), f"{ep}/{t}"))
        assert close(answer, logits), (kind, t, list(answer.axes), logits.tolist())
    return ep


def restarts(values: dict) -> dict[str, int]:
    return {k: int(v) for k, v in values.items() if k.startswith("stack_restarts_")}


# ---------------------------------------------------------------------------------- 1. same actions
@pytest.mark.parametrize("kind", ["rgb8", "bgr8", "mono8", "png"])
def test_every_frame_is_answered_as_the_env_s_own_stack_would_be(head, episode, kind):
    client, _, _ = head
    play(client, episode, range(len(episode)), kind)


def test_jpeg_frames_are_each_answered(head, episode):
    client, _, _ = head
    ep = client.new_episode()
    for t, (rgb, obs, _) in enumerate(episode):
        answer = client.ask(as_message("jpeg", rgb, obs, client.next_stamp(), f"{ep}/{t}"))
        assert answer.header.frame_id == "teacher" and len(answer.axes) == 2, t


# ---------------------------------------------------------------------------------- 2. stack restarts
TRIGGER = 40  # a frame far from the first ones: its padded stack differs from the continued one


def _small(rgb: np.ndarray) -> np.ndarray:
    return cv2.resize(rgb, (300, 200), interpolation=cv2.INTER_AREA)


@pytest.mark.parametrize("reason", ["episode", "service", "backwards", "gap", "size", "no restart: encoding"])
def test_a_stack_restart_pads_with_the_frame_and_is_counted_by_reason(head, episode, policy, reason):
    client, _, _ = head
    ep = play(client, episode, range(6))
    last_stamp = client.stamp
    before = restarts(client.diag_after(time.time_ns()))
    rgb = episode[TRIGGER][0]
    stamp, kind = client.next_stamp(), "rgb8"
    if reason == "episode":
        ep = client.new_episode()
    elif reason == "service":
        client.call_reset_stack()
    elif reason == "backwards":
        stamp = last_stamp - DT_NS // 2
    elif reason == "gap":  # a camera-like stream (ids without env_node's episodes): the gap rule applies
        stamp = client.next_stamp(1_500_000_000)  # stack_timeout_s is 1.0 (header stamps)
        ep = "camera"
    elif reason == "size":
        rgb = _small(rgb)
    elif reason == "no restart: encoding":
        kind = "bgr8"  # the same picture in another encoding: the same grey frame, so the stack goes on
    frame = policy.contract.frame(rgb, "rgb8")
    padded = policy.logits(np.repeat(frame[None], 4, axis=0))[0]
    continued = policy.logits(np.concatenate([episode[5][1][1:], frame[None]]))[0]
    assert np.abs(padded - continued).max() > 100 * ATOL, "the test could not tell a restart from a push"
    answer = client.ask(as_message(kind, rgb, episode[TRIGGER][1], stamp, f"{ep}/{TRIGGER}"))
    if reason.startswith("no restart"):
        assert close(answer, continued), (reason, list(answer.axes), continued.tolist())
        after = restarts(client.diag_after(time.time_ns()))
        assert after == {k: before.get(k, 0) for k in after}, (before, after)
        return
    assert close(answer, padded), (reason, list(answer.axes), padded.tolist(), continued.tolist())
    # the stack goes on from the restart
    rgb2 = episode[TRIGGER + 1][0] if reason != "size" else _small(episode[TRIGGER + 1][0])
    frame2 = policy.contract.frame(rgb2, "rgb8")
    expected = policy.logits(np.stack([frame, frame, frame, frame2]))[0]
    answer = client.ask(as_message(kind, rgb2, episode[TRIGGER + 1][1], client.next_stamp(), f"{ep}/{TRIGGER + 1}"))
    assert close(answer, expected), (reason, list(answer.axes), expected.tolist())
    after = restarts(client.diag_after(time.time_ns()))
    moved = {k: after[k] - before.get(k, 0) for k in after if after[k] != before.get(k, 0)}
    assert moved == {f"stack_restarts_{reason}": 1}, (before, after)


# ---------------------------------------------------------------------------------- 3. resend
def test_a_slow_answer_does_not_restart_a_stack_that_has_episode_ids(head, episode, policy):
    """With env_node's episode ids the episode rule decides: a gap longer than stack_timeout_s (a head
    swap loading, a slow answer) continues the stack instead of restarting it mid-episode."""
    client, _, _ = head
    ep = play(client, episode, range(6))
    before = restarts(client.diag_after(time.time_ns()))
    rgb, obs, logits = episode[6]
    answer = client.ask(as_message("rgb8", rgb, obs, client.next_stamp(1_500_000_000), f"{ep}/6"))
    assert close(answer, logits), (list(answer.axes), logits.tolist())  # the continued stack: the env's own
    assert restarts(client.diag_after(time.time_ns())) == before


def test_a_resend_is_answered_again_and_not_pushed_twice(head, episode):
    client, _, _ = head
    ep = client.new_episode()
    for t in range(10):
        rgb, obs, logits = episode[t]
        msg = as_message("rgb8", rgb, obs, client.next_stamp(), f"{ep}/{t}")
        assert close(client.ask(msg), logits), t
        if t == 6:
            diag = client.diag_after(time.time_ns())
            before, decoded = int(diag["resends"]), int(diag["decoded"])
            again = client.ask(msg)  # the same message, same stamp: what env_node resends
            assert close(again, logits) and len(client.answers[stamp_to_ns(msg.header.stamp)]) == 2
            # answered from the stack it made: the frame is not decoded (nor converted) a second time
            assert int(client.diag_after(time.time_ns())["decoded"]) == decoded
    diag = client.diag_after(time.time_ns())
    assert int(diag["resends"]) == before + 1 and int(diag["decoded"]) == decoded + 3  # frames 7, 8, 9


def test_a_copy_of_the_last_frame_with_a_broken_header_is_refused_not_taken_for_a_resend(head, episode):
    """Same stamp, id and bytes but another step: not what env_node resends, so it is read, and refused."""
    client, _, _ = head
    ep = client.new_episode()
    rgb, obs, logits = episode[0]
    msg = as_message("rgb8", rgb, obs, client.next_stamp(), f"{ep}/0")
    assert close(client.ask(msg), logits)
    diag = client.diag_after(time.time_ns())
    resends, step_errors = int(diag["resends"]), int(diag.get("malformed_step", 0))
    broken = as_message("rgb8", rgb, obs, stamp_to_ns(msg.header.stamp), f"{ep}/0")
    broken.step = msg.step - 1  # shorter than width x channels
    client.publish(broken)
    client.spin_until(lambda: int(client.diag_after(time.time_ns()).get("malformed_step", 0)) == step_errors + 1, 10,
                      "the broken copy counted as malformed")
    assert int(client.diag_after(time.time_ns())["resends"]) == resends
    assert len(client.answers[stamp_to_ns(msg.header.stamp)]) == 1  # no second answer


def test_frames_while_inactive_are_each_ignored_once_resends_included(head, episode):
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    client, _, _ = head
    change_state = client.node.create_client(ChangeState, "/head_node/change_state")

    def change(transition: int) -> None:
        assert change_state.wait_for_service(timeout_sec=10)
        future = change_state.call_async(ChangeState.Request(transition=Transition(id=transition)))
        client.spin_until(future.done, 20, f"transition {transition}")
        assert future.result().success

    ep = client.new_episode()
    first = as_message("rgb8", *episode[0][:2], client.next_stamp(), f"{ep}/0")
    assert close(client.ask(first), episode[0][2])
    before = int(client.diag_after(time.time_ns())["ignored"])
    change(Transition.TRANSITION_DEACTIVATE)
    try:
        second = as_message("rgb8", *episode[1][:2], client.next_stamp(), f"{ep}/1")
        for msg in (first, second, second):  # a resend of the last pushed frame, a new frame, its resend
            client.publish(msg)
        client.spin_until(lambda: int(client.diag_after(time.time_ns())["ignored"]) >= before + 3, 10, "3 frames ignored")
        client.spin(0.3)
        assert int(client.diag_after(time.time_ns())["ignored"]) == before + 3  # each once, not twice
        assert len(client.answers[stamp_to_ns(first.header.stamp)]) == 1
        assert stamp_to_ns(second.header.stamp) not in client.answers
    finally:
        change(Transition.TRANSITION_ACTIVATE)
    assert close(client.ask(second), episode[1][2])  # active again: the stack continues where it was


def test_frames_that_all_carry_one_stamp_are_each_pushed_not_taken_for_resends(head, episode):
    """A publisher that never sets header.stamp (every frame stamped the same): equal stamps with other
    bytes are new frames, answered from the pushed stack (and counted as repeated_stamps); only the same
    stamp, id and bytes is a resend."""
    client, _, _ = head
    ep = client.new_episode()
    stamp = client.next_stamp(5_000_000_000)  # past the gap: this stream starts fresh
    before = int(client.diag_after(time.time_ns())["repeated_stamps"])
    for t in range(6):
        rgb, obs, logits = episode[t]
        answer = client.ask(as_message("rgb8", rgb, obs, stamp, f"{ep}/{t}"))
        assert close(answer, logits), (t, list(answer.axes), logits.tolist())
    assert int(client.diag_after(time.time_ns())["repeated_stamps"]) == before + 5


def test_a_frame_sent_raw_and_compressed_is_answered_once(head, episode):
    """A publisher that sends both forms (env_node compressed:=true, image_transport): whichever copy
    comes first is pushed and answered; the copy on the other topic is counted, not answered, and the
    stack is not pushed twice (the next frame's answer equals the reference)."""
    client, _, _ = head
    ep = client.new_episode()
    before = int(client.diag_after(time.time_ns())["other_transport_copies"])
    for t in range(8):
        rgb, obs, logits = episode[t]
        stamp = client.next_stamp()
        first, second = (as_message("rgb8", rgb, obs, stamp, f"{ep}/{t}"), as_message("png", rgb, obs, stamp, f"{ep}/{t}"))
        if t % 2:
            first, second = second, first
        assert close(client.ask(first), logits), t
        client.publish(second)
        client.spin(0.2)
        assert len(client.answers[stamp]) == 1, f"step {t}: the copy on the other topic was answered"
    assert int(client.diag_after(time.time_ns())["other_transport_copies"]) == before + 8


# ---------------------------------------------------------------------------------- 4. bad input
def _png(rgb: np.ndarray) -> bytes:
    return bytes(frame_to_compressed(rgb, "rgb8", 0, "").data)


def malformed_frames(rgb: np.ndarray) -> list[tuple[str, object]]:
    """(kind, message) for every kind of malformed frame; stamps are set when sent."""
    png = _png(rgb)
    huge = png[:16] + struct.pack(">II", 100_000, 100_000) + png[24:]  # IHDR declares 10^10 pixels
    corrupt = png[:64] + bytes(len(png) - 64)  # a real header, zeroed image data

    def image(encoding, height, width, step, data):
        return Image(encoding=encoding, height=height, width=width, step=step, data=data)

    def compressed(data, fmt="png"):
        return CompressedImage(format=fmt, data=data)

    mono = bytes(84 * 84)
    return [
        ("encoding", image("yuv422", 84, 84, 168, bytes(84 * 168))),
        ("size", image("rgb8", 0, 0, 0, b"")),
        ("size", image("mono8", 1, 1, 1, b"\x80")),  # below MIN_SIDE (8x8): refused, not resized
        ("size", image("rgb8", 100_000, 100_000, 300_000, mono)),  # over MAX_PIXELS: refused before allocation
        ("data", image("mono8", 84, 84, 84, mono[:100])),
        ("step", image("rgb8", 84, 84, 100, bytes(84 * 252))),
        ("size", compressed(huge)),
        ("compressed", compressed(corrupt)),
        ("compressed", compressed(b"\xff\xd8" + bytes(range(256)) * 4, "jpeg")),
        ("compressed", compressed(b"not an image at all")),
    ]


def _stamped(msg, stamp: int, frame_id: str):
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    msg.header.frame_id = frame_id
    return msg


def test_each_malformed_frame_is_counted_by_kind_unanswered_and_the_next_frame_served(head, episode):
    client, node, log_path = head
    ep = play(client, episode, range(2))
    counts = client.diag_after(time.time_ns())
    bad = malformed_frames(episode[0][0])
    refused = []
    for k, (kind, msg) in enumerate(bad):
        stamp = client.next_stamp()
        client.publish(_stamped(msg, stamp, f"{ep}/bad{k}"))
        refused.append(stamp)
        t = 2 + k  # the malformed frame was not pushed: the stack goes on as the env's
        rgb, obs, logits = episode[t]
        answer = client.ask(as_message("rgb8", rgb, obs, client.next_stamp(), f"{ep}/{t}"))
        assert close(answer, logits), (kind, t)
    expected = {}
    for kind, _ in bad:
        expected[f"malformed_{kind}"] = expected.get(f"malformed_{kind}", 0) + 1
    deadline = time.monotonic() + 10
    while True:
        now = client.diag_after(time.time_ns())
        moved = {k: int(now.get(k, 0)) - int(counts.get(k, 0)) for k in expected}
        if moved == expected or time.monotonic() > deadline:
            break
    assert moved == expected
    assert all(s not in client.answers for s in refused)
    log = log_path.read_text()
    for kind in set(expected):
        assert log.count(f"malformed frame ({kind.removeprefix('malformed_')})") == 1, (kind, log[-3000:])
    assert node.poll() is None


def test_500_malformed_frames_unpaced_leave_the_node_serving(head, episode):
    client, node, _ = head
    ep = play(client, episode, range(3))
    before = int(client.diag_after(time.time_ns())["malformed"])
    bad = malformed_frames(episode[0][0])
    for k in range(500):
        client.publish(_stamped(bad[k % len(bad)][1], client.next_stamp(1000), f"{ep}/bad"))
    rgb, obs, logits = episode[3]
    assert close(client.ask(as_message("rgb8", rgb, obs, client.next_stamp(), f"{ep}/3"), timeout=60), logits)
    client.spin_until(lambda: int(client.head_diags[-1][1]["malformed"]) >= before + 500, 30, "500 malformed counted")
    assert int(client.head_diags[-1][1]["malformed"]) == before + 500
    assert node.poll() is None


# ---------------------------------------------------------------------------------- 5. clean stop
FLOODER = r"""
import sys, time
import numpy as np, rclpy
from rclpy.node import Node
from sensor_msgs.msg import Image, Joy
from vkd_env.images import frame_to_image
from vkd_env.topics import ACTION_QOS, OBS_QOS
rclpy.init()
node = Node("vkd_test_flooder")
pub = node.create_publisher(Image, "/vkd/flood_image", OBS_QOS)
served = []
node.create_subscription(Joy, "/vkd/flood_action", served.append, ACTION_QOS)
frames = [np.random.default_rng(k).integers(0, 256, (400, 600, 3), dtype=np.uint8) for k in range(8)]
t, said = 0, False
while True:
    t += 1
    pub.publish(frame_to_image(frames[t % 8], "rgb8", t * 20_000_000, f"vkd/cartpole/0/{t}"))
    rclpy.spin_once(node, timeout_sec=0)
    if len(served) >= 20 and not said:
        print("serving", flush=True)
        said = True
"""


@pytest.mark.parametrize("sig,burst", [(signal.SIGINT, 1), (signal.SIGTERM, 1), (signal.SIGINT, 3)],
                         ids=["SIGINT", "SIGTERM", "3xSIGINT"])
def test_a_signal_at_any_moment_while_serving_ends_the_node_cleanly(home, tmp_path, sig, burst):
    procs = Processes(tmp_path)
    try:
        node = procs.start([ROS2, "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=teacher",
                            "-p", "input:=frames", "-p", "image_topic:=/vkd/flood_image",
                            "-r", "__node:=flood_head", "-r", "/vkd/action:=/vkd/flood_action",
                            "-r", "/diagnostics:=/vkd/flood_diagnostics"],  # apart from the module's head
                           env=dict(os.environ, VKD_HOME=str(home)))
        flooder = procs.python(FLOODER)
        wait_for(lambda: "serving" in Processes.log(flooder) or flooder.poll() is not None, 60, what="frames served")
        assert flooder.poll() is None, Processes.log(flooder)
        delay = random.uniform(0.0, 0.3)
        time.sleep(delay)
        for k in range(burst):
            os.killpg(node.pid, sig)  # the whole group, as a terminal's Ctrl-C (the ros2 stand-in forwards too)
            if k < burst - 1:
                time.sleep(0.05)
        try:
            code = node.wait(timeout=20)
        except subprocess.TimeoutExpired:
            pytest.fail(f"head_node still running 20 s after the signal (delay {delay:.3f} s)")
        out = Processes.log(node)
        assert code == 0, (delay, out[-3000:])
        for bad in ("Traceback", "FATAL", "Warning", "KeyboardInterrupt", "ExternalShutdown"):
            assert bad not in out, (bad, delay, out[-3000:])
    finally:
        procs.stop_all()


# ---------------------------------------------------------------------------------- parameters
@pytest.mark.parametrize("arg,name", [("input:=bogus", "input"), ("stack_timeout_s:=0.0", "stack_timeout_s"),
                                      ("stack_timeout_s:=-1.0", "stack_timeout_s"),
                                      ("image_topic:=bad topic", "image_topic")])
def test_head_node_refuses_a_bad_frames_parameter_by_name_with_exit_code_2(home, tmp_path, arg, name):
    done = subprocess.run([ROS2, "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=teacher",
                           "-p", "input:=frames", "-p", arg], capture_output=True, text=True, timeout=60,
                          env=dict(os.environ, VKD_HOME=str(home)), stdin=subprocess.DEVNULL)
    out = done.stdout + done.stderr
    lines = [line for line in out.splitlines() if line.strip()]
    assert done.returncode == 2 and len(lines) == 1, out
    assert lines[0].startswith(f"head_node: error: parameter {name}="), out
