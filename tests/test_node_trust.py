"""Trust: what hostile input does to the nodes as real processes. Bad parameters are refused by name
(exit 2, one line), bad checkpoints leave head_node unconfigured or refuse the set, non-finite logits
get no action, a stalled action reader is survived, the recorder skips junk and foreign episodes with
a bounded pending state, and the player reports unanswered frames and stops cleanly on signals."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Image, Joy

from conftest import wait_for
from models import ENV_IDS, make_models
from rosclient import Client
from vkd_env.topics import ACTION_QOS, OBS_QOS, observation_to_image
from vkd_policy import make_head
from vkd_policy.encoder import state_sha256
from vkd_policy.policy import save_head
from vkd_train.bags import schema as bf

BIN = Path(sys.executable).parent
VKD, ROS2 = str(BIN / "vkd"), str(BIN / "ros2")
DEEP = dict(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def _run(cmd, log: Path, **env):
    """Run to completion with its output in a file; (returncode, output)."""
    with open(log, "w") as out:
        code = subprocess.call(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                               env=dict(os.environ, **env), timeout=60)
    return code, log.read_text()


def _start(procs, cmd, log: Path, **env):
    out = open(log, "w")
    proc = procs.start(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=dict(os.environ, **env))
    out.close()
    return proc


class Observer(Client):
    """A test client that also publishes observations and collects every action."""

    def __init__(self, name="vkd_test_trust"):
        super().__init__(name)
        self.obs_pub = self.node.create_publisher(Image, "/vkd/observation", OBS_QOS)
        self.answers: list[Joy] = []
        self.node.create_subscription(Joy, "/vkd/action", self.answers.append, ACTION_QOS)
        self.status: dict[str, tuple[bytes, str]] = {}
        self.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: self.status.update(
            {s.name: (s.level, s.message) for s in m.status}), 10)

    def ask(self, obs, stamp_ns, timeout=30.0) -> Joy:
        before = len(self.answers)
        self.obs_pub.publish(observation_to_image(obs, stamp_ns, "test"))
        self.spin_until(lambda: len(self.answers) > before, timeout=timeout, what=f"an answer to {stamp_ns}")
        return self.answers[-1]

    def diag(self, name):
        return self.diagnostics.get(name, {})


@pytest.fixture
def observer():
    c = Observer()
    yield c
    c.close()


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    home = make_models(tmp_path_factory.mktemp("home"), heads=("d8",))
    make_models(home / "acro", env="acrobot", heads=("d8",), seed=1)
    return home


# ---------------------------------------------------------------------------------- parameters
ENV_BAD = [("resend_s:=-1.0", "resend_s"), ("resend_s:=0.0", "resend_s"), ("resend_s:=nan", "resend_s"),
           ("resend_s:=inf", "resend_s"), ("seed:=-1", "seed"), ("env:=pong", "env"), ("mode:=fast", "mode"),
           ("renderer:=3", "renderer"), ("episodes:=-2", "episodes")]


@pytest.mark.ros
@pytest.mark.parametrize("arg,name", ENV_BAD)
def test_env_node_refuses_a_bad_parameter_by_name_with_exit_code_2(arg, name, tmp_path):
    code, out = _run([ROS2, "run", "vkd_env", "env_node", "--ros-args", "-p", arg], tmp_path / "env.log")
    assert code == 2, out
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"env_node: error: parameter {name}="), out
    assert "Traceback" not in out


@pytest.mark.ros
def test_env_node_takes_an_integer_resend_s(procs, observer, tmp_path):
    node = _start(procs, [ROS2, "run", "vkd_env", "env_node", "--ros-args", "-p", "resend_s:=1", "-p", "episodes:=1"],
                  tmp_path / "env.log")
    observer.spin_until(lambda: observer.observations, what="an observation")
    observer.spin_until(lambda: max(observer.copies.values()) >= 2, timeout=10, what="the observation sent again")
    observer.spin_until(lambda: observer.diag("vkd/env_node").get("resent", "0") != "0", timeout=10,
                        what="the copy counted as a resend after 1 s (not only as the copy for a new writer)")
    assert node.poll() is None
    node.send_signal(signal.SIGINT)
    assert node.wait(timeout=20) == 0


@pytest.mark.ros
@pytest.mark.parametrize("arg,name", [("head:=bogus", "head"), ("threads:=0", "threads"), ("backend:=gpu", "backend"),
                                      ("device:=tpu", "device"), ("env:=7", "env")])
def test_head_node_refuses_a_bad_parameter_by_name_with_exit_code_2(arg, name, home, tmp_path):
    code, out = _run([ROS2, "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=d8", "-p", arg],
                     tmp_path / "head.log", VKD_HOME=str(home))
    assert code == 2, out
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"head_node: error: parameter {name}="), out


@pytest.mark.ros
@pytest.mark.parametrize("cmd,name", [(["vkd_train", "player", "--ros-args", "-p", "rate_hz:=0.0"], "rate_hz"),
                                      (["vkd_train", "player", "--ros-args", "-p", "mode:=fast"], "mode"),
                                      (["vkd_train", "recorder", "--ros-args", "-p", "block_steps:=0"], "block_steps"),
                                      (["vkd_train", "recorder", "--ros-args", "-p", "episodes:=-1"], "episodes")])
def test_recorder_and_player_refuse_a_bad_parameter_by_name(cmd, name, tmp_path):
    code, out = _run([ROS2, "run", *cmd], tmp_path / "node.log")
    assert code == 2, out
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1 and f"error: parameter {name}=" in lines[0], out


# ---------------------------------------------------------------------------------- checkpoints
def bad_checkpoints(home: Path, folder: Path) -> dict[str, Path]:
    """One file per kind of checkpoint failure head_node must survive."""
    folder.mkdir(parents=True, exist_ok=True)
    good = home / "models/heads/cartpole_seed0_d8.pt"
    raw = good.read_bytes()
    blob = torch.load(good, weights_only=True)
    files = {}

    def put(name, data):
        files[name] = folder / f"{name}.pt"
        if isinstance(data, bytes):
            files[name].write_bytes(data)
        else:
            torch.save(data, files[name])

    put("truncated", raw[: len(raw) // 2])
    put("random_bytes", np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    put("missing_keys", {"format": blob["format"], "head": blob["head"]})
    put("metadata_missing_keys", {**blob, "metadata": '{"head": "d8"}'})
    put("wrong_types", {**blob, "metadata": 42, "head": [1, 2, 3]})
    put("wrong_tensor_type", {**blob, "head": {k: "x" for k in blob["head"]}})
    put("wrong_shapes", {**blob, "head": {k: torch.zeros(3, 3) for k in blob["head"]}})
    put("old_format", {"state_dict": blob["head"], "meta": {"head": "d8"}})
    put("plain_state_dict", dict(blob["head"]))
    acro = home / "acro/models/heads/acrobot_seed0_d8.pt"
    files["other_env"] = acro  # an Acrobot head (3 actions) with the CartPole teacher
    head = make_head("d8", 2)
    save_head(folder / "hash_mismatch.pt", "d8", head, 2, ENV_IDS["cartpole"], "0" * 64,
              "models/teachers/cartpole_seed0.pt", {})
    files["hash_mismatch"] = folder / "hash_mismatch.pt"
    return files


def param_set(name, value, home):
    return subprocess.run([ROS2, "param", "set", "/head_node", name, value, "--timeout", "20"],
                          capture_output=True, text=True, timeout=60, env=dict(os.environ, VKD_HOME=str(home)))


@pytest.mark.ros
@pytest.mark.slow
def test_bad_checkpoints_leave_head_node_unconfigured_or_refuse_the_set(procs, observer, home, tmp_path):
    bad = bad_checkpoints(home, tmp_path / "bad")
    node = _start(procs, [ROS2, "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=d8",
                          "-p", f"head_checkpoint:={bad['old_format']}"], tmp_path / "head.log", VKD_HOME=str(home))
    observer.spin_until(lambda: "vkd/head_node" in observer.status, timeout=30, what="head diagnostics")
    level, message = observer.status["vkd/head_node"]
    assert level == DiagnosticStatus.ERROR and "old_format.pt" in message and "vkd-policy-1" in message, message
    assert node.poll() is None
    good = home / "models/heads/cartpole_seed0_d8.pt"
    done = param_set("head_checkpoint", str(good), home)
    assert done.returncode == 0, done.stdout + done.stderr
    obs = np.zeros((4, 84, 84), np.uint8)
    assert observer.ask(obs, 10).header.frame_id == "d8"
    for k, (kind, path) in enumerate(bad.items()):
        refused = param_set("head_checkpoint", str(path), home)
        assert refused.returncode == 1, (kind, refused.stdout, refused.stderr)
        assert path.name in refused.stdout or kind in ("other_env", "hash_mismatch"), (kind, refused.stdout)
        assert node.poll() is None, (kind, (tmp_path / "head.log").read_text()[-3000:])
        assert observer.ask(obs, 100 + k).header.frame_id == "d8"  # the old head keeps serving
    log = (tmp_path / "head.log").read_text()
    assert "Traceback" not in log and "FATAL" not in log
    for kind in ("truncated", "random_bytes", "wrong_shapes", "hash_mismatch", "other_env"):
        assert f"{kind}" in log or kind in ("hash_mismatch", "other_env")
    assert "encoder mismatch" in log and "actions" in log


# ---------------------------------------------------------------------------------- logits
@pytest.mark.ros
@pytest.mark.slow
def test_nan_logits_get_no_action_and_are_counted(procs, observer, home, tmp_path):
    head = make_head("d8", 2)
    with torch.no_grad():
        for p in head.parameters():
            p.fill_(float("nan"))
    teacher = torch.load(home / "models/teachers/cartpole_seed0.pt", weights_only=True)
    enc = {k: v for k, v in teacher["encoder"].items()}
    nan_head = save_head(tmp_path / "nan.pt", "d8", head, 2, ENV_IDS["cartpole"], state_sha256(enc),
                         "models/teachers/cartpole_seed0.pt", {})
    node = _start(procs, [ROS2, "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=d8",
                          "-p", f"head_checkpoint:={nan_head}"], tmp_path / "head.log", VKD_HOME=str(home))
    observer.spin_until(lambda: observer.diag("vkd/head_node").get("frames") == "0", timeout=30, what="head serving")
    for k in range(3):
        observer.obs_pub.publish(observation_to_image(np.full((4, 84, 84), k, np.uint8), 1_000 + k, "test"))
        observer.spin(0.2)
    observer.spin_until(lambda: observer.diag("vkd/head_node").get("nonfinite_logits") == "3", timeout=10,
                        what="3 non-finite frames counted")
    assert observer.answers == [] and observer.diag("vkd/head_node")["actions"] == "0"
    assert node.poll() is None and "non-finite logits" in (tmp_path / "head.log").read_text()


# ---------------------------------------------------------------------------------- back-pressure
STALLED = """
import sys, time, rclpy
from rclpy.node import Node
from sensor_msgs.msg import Joy
from vkd_env.topics import ACTION_QOS
rclpy.init()
node = Node("vkd_test_stalled_reader")
node.create_subscription(Joy, "/vkd/action", lambda m: None, ACTION_QOS)
print("subscribed", flush=True)
time.sleep(600)  # never spins: nothing is ever taken from the reader
"""


@pytest.mark.ros
@pytest.mark.slow
def test_a_stalled_action_reader_is_survived_and_counted(procs, observer, home, tmp_path):
    _start(procs, [sys.executable, "-c", STALLED], tmp_path / "stalled.log")
    node = _start(procs, [ROS2, "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=d8"],
                  tmp_path / "head.log", VKD_HOME=str(home))
    obs = np.zeros((4, 84, 84), np.uint8)
    observer.ask(obs, 1, timeout=30)
    wait_for(lambda: "subscribed" in (tmp_path / "stalled.log").read_text(), 20, what="the stalled reader")
    pub = observer.node.create_publisher(Image, "/vkd/observation",
                                         QoSProfile(**DEEP, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    observer.spin_until(lambda: pub.get_subscription_count() >= 1, what="head_node to discover the publisher")
    msg = observation_to_image(obs, 0, "test")
    sent = 0

    def failed():
        return int(observer.diag("vkd/head_node").get("publish_failed", "0"))

    deadline = time.monotonic() + 240
    while failed() < 3 and time.monotonic() < deadline:
        # paced by what the head has taken (the answers this observer got, or the head's 1 Hz count once its
        # publishes fail): the observation reader never fills up, and the head never waits for frames
        frames = max(len(observer.answers), int(observer.diag("vkd/head_node").get("frames", "0")))
        while sent - frames < 200:
            sent += 1
            msg.header.stamp.sec, msg.header.stamp.nanosec = 10 + sent // 10**9, sent % 10**9
            pub.publish(msg)
        observer.spin(0.05)
        assert node.poll() is None, (tmp_path / "head.log").read_text()[-3000:]
    d = observer.diag("vkd/head_node")
    assert failed() >= 3, f"no publish failure after {sent} frames: {d}"
    assert int(d["frames"]) > 5000 and node.poll() is None
    assert "publish on /vkd/action failed" in (tmp_path / "head.log").read_text()
    node.send_signal(signal.SIGINT)
    assert node.wait(timeout=30) == 0


# ---------------------------------------------------------------------------------- recorder
@pytest.mark.ros
@pytest.mark.slow
def test_recorder_skips_junk_and_foreign_episodes_with_a_bounded_pending_state(procs, observer, home, tmp_path):
    from vkd_train.bags import dataset

    teacher, out = home / "models/teachers/cartpole_seed0.pt", tmp_path / "bag"
    rec = _start(procs, [ROS2, "run", "vkd_train", "recorder", "--ros-args", "-p", f"teacher:={teacher}",
                         "-p", f"out:={out}", "-p", "episodes:=2", "-p", "max_pending:=20"], tmp_path / "rec.log")
    obs_pub = observer.node.create_publisher(Image, "/vkd/observation",
                                             QoSProfile(**DEEP, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    ep_pub = observer.node.create_publisher(DiagnosticArray, "/vkd/episode", QoSProfile(**DEEP))
    observer.spin_until(lambda: obs_pub.get_subscription_count() >= 1 and ep_pub.get_subscription_count() >= 1,
                        timeout=30, what="the recorder's subscriptions")
    good = np.zeros((4, 84, 84), np.uint8)
    junk = []
    for field, value in (("encoding", "rgb8"), ("height", 42), ("data", bytes(10))):
        img = observation_to_image(good, 5, "vkd/cartpole/0/0")
        setattr(img, field, value)
        junk.append(img)
    junk.append(observation_to_image(good, 6, "vkd/acrobot/0/0"))  # another env's frames
    for img in junk:
        obs_pub.publish(img)
        observer.spin(0.02)
    for k in range(30):  # observations no transition will ever complete (a foreign publisher, resets)
        obs_pub.publish(observation_to_image(good, 10_000 + k, f"vkd/cartpole/99/{k}"))
        observer.spin(0.01)
    observer.spin_until(lambda: observer.diag("vkd/recorder").get("pending_dropped") == "10", timeout=20,
                        what="the observations taken")  # all endpoints discovered both ways by now
    ep_pub.publish(DiagnosticArray())  # empty: no status at all
    foreign = DiagnosticStatus(name="vkd/episode/0", hardware_id="someone/else", values=[KeyValue(key="return", value="1")])
    ep_pub.publish(DiagnosticArray(status=[foreign]))
    unknown = DiagnosticStatus(name="vkd/episode/0", hardware_id=ENV_IDS["cartpole"], values=[])
    msg = DiagnosticArray(status=[unknown])
    msg.header.stamp.sec = 12345  # ends on no observation the recorder answered
    ep_pub.publish(msg)
    want = {"malformed": "4", "malformed_encoding": "1", "malformed_size": "1", "malformed_data_length": "1",
            "malformed_episode": "1", "foreign": "3", "foreign_observation": "1", "foreign_episode": "2",
            "pending": "20", "pending_dropped": "10", "episodes": "0"}

    def seen():
        d = observer.diag("vkd/recorder")
        return {k: d.get(k) for k in want}

    try:
        observer.spin_until(lambda: seen() == want, timeout=20, what="the recorder's counts")
    except AssertionError as error:
        raise AssertionError(f"{seen()} != {want}\n{(tmp_path / 'rec.log').read_text()[-3000:]}") from error
    assert rec.poll() is None
    _start(procs, [ROS2, "run", "vkd_env", "env_node", "--ros-args", "-p", "env:=cartpole", "-p", "episodes:=2"],
           tmp_path / "env.log")
    assert rec.wait(timeout=120) == 0, (tmp_path / "rec.log").read_text()[-3000:]
    log = (tmp_path / "rec.log").read_text()
    assert "Traceback" not in log and log.count("skipped a malformed message (encoding)") == 1
    assert dataset.load(out).n_episodes == 2  # the foreign episode results did not count


# ---------------------------------------------------------------------------------- player
def write_bag(path: Path, steps=200, episode_len=50) -> tuple[Path, list[int]]:
    from vkd_train.bags.writer import KDBagWriter

    w = KDBagWriter(path, {"test": True}, block_steps=32)
    actions = []
    for k in range(steps):
        stamp, action = 1_000_000 + k, (k // 3) % 2
        actions.append(action)
        obs = np.full((4, 84, 84), k % 256, np.uint8)
        w.add_step(stamp, serialize_message(observation_to_image(obs, stamp, f"vkd/cartpole/0/{k}")),
                   bf.encode_features(np.zeros(512, np.float32)), bf.encode_action(stamp, np.zeros(2, np.float32), action),
                   bf.encode_transition(stamp, [1.0, 0.0, 0.0, float(k // episode_len), float(k % episode_len)]))
    w.close()
    return path, actions


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    return write_bag(tmp_path_factory.mktemp("bag") / "cartpole")


@pytest.mark.ros
@pytest.mark.slow
def test_rate_mode_reports_unanswered_frames_and_agreement_over_the_answered(procs, observer, bag, tmp_path):
    path, actions = bag
    answered = []

    def answer(msg):  # a head that answers every other frame, agreeing with the teacher on half of those
        k = int(msg.header.frame_id.split("/")[-1])
        if k % 2 == 0:
            a = actions[k] if k % 4 == 0 else 1 - actions[k]
            observer.answer(msg, a)
            answered.append(k)

    observer.node.create_subscription(Image, "/vkd/observation", answer,
                                      QoSProfile(**DEEP, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    player = _start(procs, [VKD, "bag", "play", str(path), "--mode", "rate", "--rate", "100"], tmp_path / "play.log")
    observer.spin_until(lambda: player.poll() is not None, timeout=60, what="the player to finish")
    out = (tmp_path / "play.log").read_text()
    assert player.returncode == 0, out
    n = len(answered)
    assert 50 <= n <= 100, out
    assert f"answered {n}/200 observations ({200 - n} published ones unanswered)" in out
    agree = np.mean([(k % 4 == 0) for k in answered])
    assert f"action agreement with the teacher {agree:.4f} over the {n} answered" in out
    assert f"warning: {200 - n} of 200 observations" in out and "went unanswered at 100 Hz" in out
    assert "teacher nan" not in out and "Traceback" not in out


@pytest.mark.ros
@pytest.mark.slow
def test_with_no_head_the_player_says_so(procs, bag, tmp_path):
    player = _start(procs, [VKD, "bag", "play", str(bag[0]), "--mode", "rate", "--rate", "500"], tmp_path / "play.log")
    assert player.wait(timeout=60) == 1
    out = (tmp_path / "play.log").read_text()
    assert "no head answered any of 200 observations: is head_node running on this domain" in out, out
    assert "teacher nan" not in out and "Traceback" not in out


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("how", ["vkd bag play SIGINT", "ros2 run player SIGTERM"])
def test_signal_bursts_end_the_player_cleanly(procs, bag, tmp_path, how):
    log = tmp_path / "play.log"
    if how.startswith("vkd"):
        cmd, sig = [VKD, "bag", "play", str(bag[0])], signal.SIGINT
    else:
        cmd, sig = [ROS2, "run", "vkd_train", "player", "--ros-args", "-p", f"bag:={bag[0]}"], signal.SIGTERM
    player = _start(procs, cmd, log)  # lockstep, no head: it waits for the first answer
    wait_for(lambda: "playing 200 observations" in log.read_text(), 30, what="the player to start playing")
    for _ in range(20):  # a terminal's Ctrl-C reaches the whole process group, and users press it repeatedly
        os.killpg(player.pid, sig)
        time.sleep(0.01)
    assert player.wait(timeout=30) == 1  # nothing was answered
    out = log.read_text()
    for bad in ("Traceback", "KeyboardInterrupt", "FATAL", "ExternalShutdown"):
        assert bad not in out, out
    assert "interrupted after publishing 1 of 200 observations; no head answered" in out, out


# ------------------------------------------------------------------ a clean-up that never ends
STUCK_NODE = r"""
import re, sys, threading, time
from rclpy.node import Node
from vkd_env import spin

spin.STOP_GRACE_S = 2.0


def idle_helper():
    time.sleep(3600)


class Stuck(Node):
    def __init__(self):
        super().__init__("vkd_test_stuck")
        threading.Thread(target=idle_helper, daemon=True).start()
        print("ready", flush=True)  # here, not before run_node: its stop handlers are in by now

    def close(self):
        print("closing", flush=True)
        # stuck in C holding the GIL (exponential backtracking): no Python thread can run, only faulthandler's
        re.match(r"(a|aa)*c", "a" * 60)


class Busy(Node):  # its main thread stuck in a callback, in C, holding the GIL: only C-level handlers run
    def __init__(self):
        super().__init__("vkd_test_busy")
        threading.Thread(target=idle_helper, daemon=True).start()
        self.create_timer(0.5, self.on_timer)
        print("ready", flush=True)

    def on_timer(self):
        print("stuck", flush=True)
        re.match(r"(a|aa)*c", "a" * 60)


finish = None
if sys.argv[1] == "busy":
    sys.exit(spin.run_node("busy", Busy, []))
if sys.argv[1] == "finish":  # a node with a clean-up of its own: stacks, but never cut short
    def finish(node, stop):
        print("closing", flush=True)
        time.sleep(4)
        print("finished", flush=True)
        return 0
sys.exit(spin.run_node("stuck", Stuck, [], finish=finish))
"""


@pytest.mark.parametrize("kind,sig", [("close", signal.SIGINT), ("close", signal.SIGTERM), ("finish", signal.SIGINT)])
def test_a_clean_up_that_hangs_after_a_signal_dumps_every_stack_and_only_a_node_with_nothing_to_save_exits(
        tmp_path, kind, sig):
    """The rare shutdown hang (issues 13/18) made visible: STOP_GRACE_S after the stop every thread's stack is on
    stderr even while the main thread is stuck in C holding the GIL; a node without a finish then exits 1, one
    with a finish (the recorder's bag) is left to finish and exits 0."""
    log = tmp_path / "stuck.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-c", STUCK_NODE, kind], stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
    try:
        wait_for(lambda: "ready" in log.read_text() or proc.poll() is not None, 60, what="the node up")
        time.sleep(0.5)  # spinning
        proc.send_signal(sig)
        code = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = log.read_text()
    assert "closing" in text, text
    assert "Timeout (0:00:02)!" in text and "in idle_helper" in text, text  # every thread's stack
    if kind == "close":
        assert code == 1 and "in close" in text, (code, text)
    else:
        assert code == 0 and "finished" in text, (code, text)


def test_kill_usr1_writes_every_stack_of_a_node_stuck_in_c(tmp_path):
    log = tmp_path / "busy.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-c", STUCK_NODE, "busy"], stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
    try:
        wait_for(lambda: "stuck" in log.read_text() or proc.poll() is not None, 60, what="the node stuck")
        proc.send_signal(signal.SIGUSR1)
        wait_for(lambda: "in on_timer" in log.read_text() or proc.poll() is not None, 20, what="the stacks")
        text = log.read_text()
        assert "in on_timer" in text and "in idle_helper" in text, text
        assert proc.poll() is None  # a dump, not an exit
    finally:
        proc.kill()
        proc.wait()


HANDLER_LOCKS = r"""
import signal, sys
from vkd_env import spin

stop = spin.init_with_stop_flag([])
handler = signal.getsignal(signal.SIGINT)
calls = []


def profile(frame, event, arg):
    if event == "c_call":
        calls.append(f"{type(getattr(arg, '__self__', None)).__name__}.{arg.__name__}")


for sig in (signal.SIGINT, signal.SIGTERM):
    handler = signal.getsignal(sig)
    sys.setprofile(profile)
    handler(sig, None)
    handler(sig, None)
    sys.setprofile(None)
print("set" if stop.is_set() else "not set", calls, flush=True)
spin.ignore_stop_signals()
"""


def test_the_stop_signal_handler_takes_no_lock_so_a_second_signal_inside_it_cannot_deadlock(tmp_path):
    """The shutdown hang of issues 13/18, found with py-spy on a head_node stuck after SIGINT under a frame flood: the
    handler set a threading.Event, whose set() takes a lock; the forwarded second signal ran the handler again
    inside the first set() and waited on that lock for ever. Every C call the handler makes is recorded; none may
    acquire a lock (planted: the Event back -> lock.__enter__)."""
    done = subprocess.run([sys.executable, "-c", HANDLER_LOCKS], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.startswith("set "), done.stdout
    # no C call at all (a lock, a write, a queue: each can be mid-call when the second signal lands); the only
    # entries are the profiler's own switch-offs
    assert done.stdout.split(" ", 1)[1].strip() == str(["module.setprofile"] * 2), done.stdout
