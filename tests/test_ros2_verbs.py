"""The ``ros2`` stand-in's graph verbs (``tools/ros2verbs``) against real processes over Fast DDS.

Every check compares a verb's output with what a node really did: a Joy publisher of our own logs each
message it sent, env_node's observation is read back by an rclpy subscriber, a tiny LifecycleNode logs
its transitions. User mistakes must get ros2cli's one-line answers, never a traceback.
"""
from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from conftest import ROOT, wait_for

ROS2 = str(Path(sys.executable).parent / "ros2")
SPIN = "15"  # --spin-time for lookups: they return as soon as they find what they look for
HZ_REPORT = re.compile(r"average rate: (\d+\.\d{3})\n\tmin: (\d+\.\d{3})s max: (\d+\.\d{3})s "
                       r"std dev: (\d+\.\d{5})s window: (\d+)")

JOY_PUBLISHER = r"""
import json, sys, rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Joy

rclpy.init()
node = Node("vkd_test_joy")
pub = node.create_publisher(Joy, "vkd/test_joy", QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
node.create_subscription(Joy, "vkd/action", lambda msg: None, 10)
sent = open(sys.argv[1], "w")
count = [0]

def tick():
    k = count[0] = count[0] + 1
    msg = Joy()
    msg.header.stamp = node.get_clock().now().to_msg()
    msg.header.frame_id = f"joy/{k}"
    msg.axes = [0.25 * k, -1.5]
    msg.buttons = [k, 2 * k, 7]
    pub.publish(msg)
    sent.write(json.dumps({"sec": msg.header.stamp.sec, "nanosec": msg.header.stamp.nanosec,
                           "frame_id": msg.header.frame_id, "axes": list(msg.axes),
                           "buttons": list(msg.buttons)}) + "\n")
    sent.flush()

node.create_timer(0.05, tick)  # 20 Hz
print("READY", flush=True)
try:
    rclpy.spin(node)
except Exception:
    pass
"""

LIFECYCLE_NODE = r"""
import sys, rclpy
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn

class Managed(LifecycleNode):
    def on_configure(self, state):
        print("ON_CONFIGURE", flush=True)
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state):
        refuse = self.get_parameter("refuse_activate").value
        print("ON_ACTIVATE refused" if refuse else "ON_ACTIVATE", flush=True)
        return TransitionCallbackReturn.FAILURE if refuse else TransitionCallbackReturn.SUCCESS

rclpy.init()
node = Managed("vkd_test_lc")
node.declare_parameter("refuse_activate", True)
print("READY", flush=True)
try:
    rclpy.spin(node)
except Exception:
    pass
"""


def ros2(*args: str, timeout: float = 90) -> subprocess.CompletedProcess:
    return subprocess.run([ROS2, *args], capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def no_traceback(done: subprocess.CompletedProcess) -> None:
    assert "Traceback" not in done.stdout + done.stderr, done.stdout + done.stderr


def echo_documents(text: str) -> list:
    """``ros2 topic echo`` output -> one parsed YAML document per message."""
    assert text.endswith("---\n"), text
    return [yaml.safe_load(part) for part in text.split("---\n")[:-1]]


def sent_messages(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def start_joy(procs, tmp_path) -> Path:
    script, sent = tmp_path / "joy_pub.py", tmp_path / "sent.jsonl"
    script.write_text(JOY_PUBLISHER)
    proc = procs.start([sys.executable, str(script), str(sent)])
    wait_for(lambda: "READY" in procs.log(proc), 60, what="the Joy publisher to start")
    wait_for(lambda: sent.exists() and sent.read_text().count("\n") >= 3, 60, what="the first Joy messages")
    return sent


def start_lifecycle(procs, tmp_path):
    script = tmp_path / "lc_node.py"
    script.write_text(LIFECYCLE_NODE)
    proc = procs.start([sys.executable, str(script)])
    wait_for(lambda: "READY" in procs.log(proc), 60, what="the lifecycle node to start")
    return proc


def start_env_node(procs):
    return procs.start([ROS2, "run", "vkd_env", "env_node", "--ros-args", "-p", "env:=cartpole",
                        "-p", "resend_s:=60.0"])


def _verbs_module(name: str):
    """Import ``tools/ros2verbs.<name>`` the way the installed ``ros2`` does (for the pure parts)."""
    package = ROOT / "tools" / "ros2verbs"
    if "ros2verbs" not in sys.modules:
        spec = importlib.util.spec_from_file_location("ros2verbs", package / "__init__.py",
                                                      submodule_search_locations=[str(package)])
        module = importlib.util.module_from_spec(spec)
        sys.modules["ros2verbs"] = module
        spec.loader.exec_module(module)
    return importlib.import_module(f"ros2verbs.{name}")


# -- without a ROS graph ------------------------------------------------------------------------------
def test_hz_statistics_and_format_match_ros2cli():
    stats = _verbs_module("topic").RateStats(window=10000)
    reports = []
    for k in range(12):  # 10 Hz, the last interval 0.102 s; asked after each message, as the verb does
        stats.arrived(k * 100_000_000 + (2_000_000 if k == 11 else 0))
        reports.append(stats.report())
    assert reports[:11] == [None] * 11  # the first report comes a second after the first interval
    report = reports[11]
    mean = (10 * 0.1 + 0.102) / 11
    std = (sum((x - mean) ** 2 for x in [0.1] * 10 + [0.102]) / 11) ** 0.5
    assert report == (f"average rate: {1 / mean:.3f}\n\tmin: 0.100s max: 0.102s std dev: {std:.5f}s window: 11")
    assert stats.report() is None  # nothing new since: no second report
    stats.arrived(2_100_000_000)
    assert stats.report() is None  # less than a second's worth of new messages
    small = _verbs_module("topic").RateStats(window=3)
    last = None
    for k in range(10):  # 2 Hz
        small.arrived(k * 500_000_000)
        last = small.report() or last
    assert last.startswith("average rate: 2.000\n") and last.endswith("window: 3")


def test_yaml_echo_format_truncates_like_ros2cli():
    from sensor_msgs.msg import CameraInfo, Image, Joy

    yamlmsg = _verbs_module("yamlmsg")
    joy = Joy(axes=[0.5, -1.0], buttons=[3, 0])
    joy.header.frame_id = "f"
    assert yamlmsg.to_yaml(joy) == ("header:\n  stamp:\n    sec: 0\n    nanosec: 0\n  frame_id: f\n"
                                    "axes:\n- 0.5\n- -1.0\nbuttons:\n- 3\n- 0\n")
    image = Image(height=84, width=84, encoding="8UC4", step=336, data=bytes(range(256)) * 110 + bytes(64))
    text = yamlmsg.to_yaml(image)
    data = yaml.safe_load(text)["data"]
    assert data == list(range(128)) + ["..."]  # ros2cli's default --truncate-length 128
    assert "data: '<sequence type: uint8, length: 28224>'" in yamlmsg.to_yaml(image, no_arr=True)
    assert yaml.safe_load(yamlmsg.to_yaml(image, truncate_length=None))["data"][200] == 200
    assert yamlmsg.to_yaml(joy.buttons) == "- 3\n- 0\n" and yamlmsg.to_yaml(joy.header.frame_id) == "f\n"
    info = CameraInfo()
    info.k[4] = 1.5  # a fixed-size array: numpy in rclpy
    assert yaml.safe_load(yamlmsg.to_yaml(info))["k"] == [0.0] * 4 + [1.5] + [0.0] * 4
    assert "k: '<array type: double[9]>'" in yamlmsg.to_yaml(info, no_arr=True)


VERBS = {"run": [], "param": ["get", "set", "list"], "node": ["list", "info"],
         "topic": ["list", "info", "type", "echo", "hz"], "service": ["list", "type", "call"],
         "lifecycle": ["nodes", "get", "set", "list"]}


def test_every_verb_and_subverb_has_help():
    top = ros2("--help")
    assert top.returncode == 0 and all(verb in top.stdout for verb in VERBS), top.stdout
    for verb, subverbs in VERBS.items():
        verb_help = ros2(verb, "--help")
        assert verb_help.returncode == 0 and f"usage: ros2 {verb}" in verb_help.stdout, verb_help.stderr
        for sub in subverbs:
            assert sub in verb_help.stdout, (verb, sub)
            done = ros2(verb, sub, "--help")
            assert done.returncode == 0 and f"usage: ros2 {verb} {sub}" in done.stdout, done.stdout + done.stderr
            description = done.stdout.split("\n\n")[1]  # the paragraph after the usage explains the subverb
            assert len(description.split()) >= 5 and not description.startswith("positional"), (verb, sub, description)
    done = ros2("topic", "pub", "/x")  # not offered: argparse says what is
    assert done.returncode == 2 and "invalid choice: 'pub'" in done.stderr and "echo" in done.stderr
    no_traceback(done)


def test_a_real_ros2cli_on_the_path_is_used_instead(tmp_path):
    real = tmp_path / "bin" / "ros2"
    real.parent.mkdir()
    real.write_text("#!/bin/sh\necho \"REAL ROS2CLI $*\"\n")
    real.chmod(0o755)
    env = dict(os.environ, PATH=f"{Path(ROS2).parent}{os.pathsep}{real.parent}{os.pathsep}{os.environ['PATH']}")
    done = subprocess.run([ROS2, "topic", "echo", "/x"], capture_output=True, text=True, env=env, timeout=30)
    assert done.stdout == "REAL ROS2CLI topic echo /x\n", done.stdout + done.stderr


def test_install_shim_points_the_installed_copy_at_the_verbs(tmp_path):
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "python").write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    (venv / "bin" / "python").chmod(0o755)
    (venv / "bin" / "activate").write_text("# activate\n")
    env = dict(os.environ, PATH="/usr/bin:/bin")  # no other ros2 on the path
    done = subprocess.run(["bash", str(ROOT / "tools" / "install_shim.sh"), str(venv)], capture_output=True,
                          text=True, env=env, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    installed = (venv / "bin" / "ros2").read_text()
    assert installed.startswith(f"#!{venv}/bin/python\n")
    assert f'VERBS_HOME = "{ROOT}/tools"' in installed
    done = subprocess.run([str(venv / "bin" / "ros2"), "lifecycle", "--help"], capture_output=True, text=True,
                          env=env, timeout=30)
    assert done.returncode == 0 and "nodes" in done.stdout and "set" in done.stdout, done.stdout + done.stderr
    # another checkout's vkd ros2 on the path (its venv active in this shell) is no real ros2cli: installed anyway
    other = tmp_path / "other" / "bin"
    other.mkdir(parents=True)
    (other / "ros2").write_text(installed)
    (other / "ros2").chmod(0o755)
    (venv / "bin" / "ros2").unlink()
    done = subprocess.run(["bash", str(ROOT / "tools" / "install_shim.sh"), str(venv)], capture_output=True, text=True,
                          env=dict(env, PATH=f"{other}:/usr/bin:/bin"), timeout=60)
    assert done.returncode == 0 and "installed" in done.stdout and (venv / "bin" / "ros2").is_file(), done.stdout


# -- against real nodes ------------------------------------------------------------------------------
@pytest.mark.ros
@pytest.mark.slow
def test_echo_prints_what_the_publisher_sent(procs, tmp_path):
    early = procs.start([ROS2, "topic", "echo", "--once", "/vkd/test_joy", "--field", "header.frame_id",
                         "--spin-time", "1"])  # before the topic exists: it says so and waits
    wait_for(lambda: "WARNING: topic [/vkd/test_joy] does not appear to be published yet" in procs.log(early), 60,
             what="echo's waiting message")
    sent_log = start_joy(procs, tmp_path)
    log = procs.output(early, timeout=60)
    assert early.returncode == 0, log
    *_, frame, separator = log.splitlines()  # after the warning (stderr): one frame id the publisher sent
    assert separator == "---" and frame in {m["frame_id"] for m in sent_messages(sent_log)}, log
    by_stamp = lambda: {(m["sec"], m["nanosec"]): m for m in sent_messages(sent_log)}  # noqa: E731

    done = ros2("topic", "echo", "--once", "vkd/test_joy", "--spin-time", SPIN)  # relative: /vkd/test_joy
    assert done.returncode == 0, done.stdout + done.stderr
    [msg] = echo_documents(done.stdout)
    stamp = (msg["header"]["stamp"]["sec"], msg["header"]["stamp"]["nanosec"])
    sent = wait_for(lambda: by_stamp().get(stamp), 10, what="the echoed message in the publisher's log")
    assert msg == {"header": {"stamp": {"sec": sent["sec"], "nanosec": sent["nanosec"]}, "frame_id": sent["frame_id"]},
                   "axes": sent["axes"], "buttons": sent["buttons"]}

    done = ros2("topic", "echo", "--once", "/vkd/test_joy", "--field", "header", "--spin-time", SPIN)
    [header] = echo_documents(done.stdout)
    sent = wait_for(lambda: by_stamp().get((header["stamp"]["sec"], header["stamp"]["nanosec"])), 10,
                    what="the echoed header in the publisher's log")
    assert header["frame_id"] == sent["frame_id"] and header["stamp"]["sec"] == sent["sec"]
    assert int(sent["frame_id"].split("/")[1]) > int(msg["header"]["frame_id"].split("/")[1])  # a later message

    done = ros2("topic", "echo", "--once", "/vkd/test_joy", "--field", "buttons", "--spin-time", SPIN)
    [buttons] = echo_documents(done.stdout)
    assert buttons in [m["buttons"] for m in sent_messages(sent_log)] and buttons[2] == 7, done.stdout

    # every message until --timeout (which counts the discovery too), in order, none repeated
    done = ros2("topic", "echo", "/vkd/test_joy", "--field", "header.frame_id", "--timeout", "8", "--spin-time", SPIN)
    frames = echo_documents(done.stdout)
    assert done.returncode == 0 and len(frames) >= 5, done.stdout + done.stderr
    numbers = [int(f.split("/")[1]) for f in frames]
    assert numbers == sorted(set(numbers)) and set(frames) <= {m["frame_id"] for m in sent_messages(sent_log)}
    no_traceback(done)


@pytest.mark.ros
@pytest.mark.slow
def test_hz_topic_info_and_node_info_match_the_publisher(procs, tmp_path):
    start_joy(procs, tmp_path)
    hz = procs.start([ROS2, "topic", "hz", "vkd/test_joy", "--spin-time", SPIN])
    try:
        info = ros2("node", "info", "/vkd_test_joy", "--spin-time", SPIN)
        assert info.returncode == 0, info.stdout + info.stderr
        lines = info.stdout.splitlines()
        assert lines[0] == "/vkd_test_joy"
        titles = ["Subscribers", "Publishers", "Service Servers", "Service Clients", "Action Servers", "Action Clients"]
        assert [line.strip() for line in lines if line.startswith("  ") and not line.startswith("    ")] == \
            [t + ":" for t in titles]
        sections = {}
        for line in lines[1:]:
            if not line.startswith("    "):
                sections[line.strip().rstrip(":")] = current = []
            else:
                current.append(line.strip())
        assert sections["Subscribers"] == ["/vkd/action: sensor_msgs/msg/Joy"]
        assert sections["Publishers"] == ["/parameter_events: rcl_interfaces/msg/ParameterEvent",
                                          "/rosout: rcl_interfaces/msg/Log", "/vkd/test_joy: sensor_msgs/msg/Joy"]
        assert "/vkd_test_joy/get_parameters: rcl_interfaces/srv/GetParameters" in sections["Service Servers"]
        assert sections["Service Clients"] == sections["Action Servers"] == sections["Action Clients"] == []

        # hz's own subscription is counted; relative and absolute names are the same topic
        wait_for(lambda: ros2("topic", "info", "vkd/test_joy").stdout ==
                 "Type: sensor_msgs/msg/Joy\nPublisher count: 1\nSubscription count: 1\n", 60,
                 what="topic info to count hz's subscription")
        verbose = ros2("topic", "info", "-v", "/vkd/test_joy", "--spin-time", "5").stdout
        assert "Node name: vkd_test_joy" in verbose and "Endpoint type: PUBLISHER" in verbose
        assert "Reliability: RELIABLE" in verbose and "Endpoint type: SUBSCRIPTION" in verbose

        # lists: hz's own node is hidden (shown with -a); the topics with their types
        names = wait_for(lambda: (lambda out: out if "/vkd_test_joy" in out else None)(
            ros2("node", "list", "-a").stdout.splitlines()), 60, what="node list to show the publisher")
        assert f"/_ros2cli_{hz.pid}" in names and f"/_ros2cli_{hz.pid}" not in ros2("node", "list").stdout
        topics = ros2("topic", "list", "-t", "--spin-time", "5").stdout.splitlines()
        assert {"/vkd/test_joy [sensor_msgs/msg/Joy]", "/vkd/action [sensor_msgs/msg/Joy]"} <= set(topics), topics
        assert ros2("topic", "type", "vkd/test_joy", "--spin-time", SPIN).stdout == "sensor_msgs/msg/Joy\n"

        wait_for(lambda: len(HZ_REPORT.findall(procs.log(hz))) >= 3, 90, what="three hz reports")
    finally:
        hz.send_signal(signal.SIGINT)  # Ctrl-C: a clean exit
    log = procs.output(hz, timeout=30)
    assert hz.returncode in (0, 130), log
    assert "Traceback" not in log
    rate, low, high, std, window = HZ_REPORT.findall(log)[-1]
    assert 10.0 <= float(rate) <= 30.0, log  # 20 Hz on a busy 2-core machine
    # std over the whole window: one 1 s stall of a loaded core among 600 periods of 0.05 s is already 0.04
    assert float(low) <= 1 / float(rate) <= float(high) and float(std) < 0.2 and int(window) >= 20, log


@pytest.mark.ros
@pytest.mark.slow
def test_env_node_observation_echo_and_reset_service(procs):
    from rosclient import Client

    env = start_env_node(procs)
    client = Client("vkd_test_observer")
    try:
        client.spin_until(lambda: client.observations, timeout=60, what="env_node's first observation")
        real = client.observations[0]
        done = ros2("topic", "echo", "--once", "vkd/observation", "--spin-time", SPIN)
        assert done.returncode == 0, done.stdout + done.stderr
        [obs] = echo_documents(done.stdout)  # the latched (transient-local) observation
        assert obs["header"]["frame_id"] == real.header.frame_id == "vkd/cartpole/0/0"
        assert obs["header"]["stamp"] == {"sec": real.header.stamp.sec, "nanosec": real.header.stamp.nanosec}
        assert (obs["height"], obs["width"], obs["encoding"], obs["step"]) == (84, 84, "8UC4", 336)
        assert obs["data"] == list(real.data[:128]) + ["..."]  # 28224 bytes, truncated as ros2cli does
        done = ros2("topic", "echo", "--once", "vkd/observation", "--no-arr", "--spin-time", SPIN)
        assert "data: '<sequence type: uint8, length: 28224>'" in done.stdout

        done = ros2("service", "call", "vkd/reset", "std_srvs/srv/Trigger", "--timeout", "60", "--spin-time", SPIN)
        assert done.returncode == 0, done.stdout + done.stderr
        assert "requester: making request: std_srvs.srv.Trigger_Request()" in done.stdout
        response = done.stdout.split("response:\n", 1)[1]
        assert response.startswith("std_srvs.srv.Trigger_Response(success=True, message='episode 1 started"), response
        client.spin_until(lambda: any(o.header.frame_id == "vkd/cartpole/1/0" for o in client.observations), 30,
                          what="the observation of the episode the reset started")
        done = ros2("topic", "echo", "--once", "vkd/observation", "--field", "header.frame_id", "--spin-time", SPIN)
        assert done.stdout == "vkd/cartpole/1/0\n---\n", done.stdout + done.stderr

        done = ros2("service", "list", "-t", "--spin-time", "5")
        assert "/vkd/reset [std_srvs/srv/Trigger]" in done.stdout.splitlines()
        assert ros2("service", "type", "vkd/reset", "--spin-time", SPIN).stdout == "std_srvs/srv/Trigger\n"
        assert env.poll() is None
    finally:
        client.close()


@pytest.mark.ros
@pytest.mark.slow
def test_lifecycle_verbs_drive_a_managed_node(procs, tmp_path):
    node = start_lifecycle(procs, tmp_path)
    done = ros2("lifecycle", "get", "/vkd_test_lc", "--spin-time", SPIN)
    assert done.stdout == "unconfigured [1]\n", done.stdout + done.stderr
    assert "/vkd_test_lc" in ros2("lifecycle", "nodes", "--spin-time", "5").stdout.splitlines()

    done = ros2("lifecycle", "set", "vkd_test_lc", "activate", "--spin-time", SPIN)  # not from unconfigured
    assert done.returncode == 1 and "not allowed from the current state 'unconfigured' [1]" in done.stderr, done.stderr
    assert "- configure [1]" in done.stderr and "- shutdown [5]" in done.stderr
    assert "ON_ACTIVATE" not in procs.log(node)
    done = ros2("lifecycle", "set", "/vkd_test_lc", "fly", "--spin-time", SPIN)
    assert done.returncode == 1 and done.stderr.startswith("Unknown transition requested, available ones are:")

    done = ros2("lifecycle", "set", "/vkd_test_lc", "configure", "--spin-time", SPIN)
    assert done.returncode == 0 and done.stdout == "Transitioning successful\n", done.stdout + done.stderr
    assert procs.log(node).count("ON_CONFIGURE") == 1
    assert ros2("lifecycle", "get", "/vkd_test_lc", "--spin-time", SPIN).stdout == "inactive [2]\n"
    listed = ros2("lifecycle", "list", "/vkd_test_lc", "--spin-time", SPIN).stdout
    assert "- activate [3]\n\tStart: inactive\n\tGoal: activating" in listed and "configure" not in listed

    done = ros2("lifecycle", "set", "/vkd_test_lc", "activate", "--spin-time", SPIN)  # the node refuses
    assert done.returncode == 1 and "Transitioning failed" in done.stderr and "'inactive' [2]" in done.stderr
    assert "ON_ACTIVATE refused" in procs.log(node)
    assert ros2("param", "set", "/vkd_test_lc", "refuse_activate", "false", "--timeout", SPIN).returncode == 0
    assert ros2("lifecycle", "set", "/vkd_test_lc", "3", "--spin-time", SPIN).stdout == "Transitioning successful\n"
    done = ros2("lifecycle", "get", "--spin-time", "5")
    assert done.stdout == "/vkd_test_lc: active [3]\n" and procs.log(node).count("ON_ACTIVATE") == 2
    no_traceback(done)


@pytest.mark.ros
@pytest.mark.slow
def test_user_mistakes_get_ros2cli_answers_not_tracebacks(procs, tmp_path):
    start_lifecycle(procs, tmp_path)
    cases = [  # (arguments, exit status, what stderr says)
        (["param", "get", "/vkd_test_lc", "nope", "--timeout", SPIN], 1, "Parameter not set"),
        (["param", "get", "/nobody", "nope", "--timeout", "2"], 1, "Node not found"),
        (["param", "set", "/vkd_test_lc", "refuse_activate"], 2, "required: value"),
        (["node", "info", "/nobody", "--spin-time", "2"], 1, "Unable to find node '/nobody'"),
        (["topic", "info", "/nothing", "--spin-time", "2"], 1, "Unknown topic '/nothing'"),
        (["topic", "echo", "bad topic!"], 1, "Invalid topic name 'bad topic!'"),
        (["topic", "echo", "/x", "nopkg/msg/Nope", "--timeout", "1"], 1, "The type 'nopkg/msg/Nope' is invalid"),
        (["topic", "echo", "/vkd_test_lc/transition_event", "--field", "nope", "--spin-time", SPIN], 1,
         "Invalid field 'nope'"),
        (["lifecycle", "get", "/nobody", "--spin-time", "2"], 1, "Node not found"),
        (["service", "call", "/vkd_test_lc/get_state", "std_srvs/srv/Trigger", "--spin-time", SPIN], 1,
         "has type lifecycle_msgs/srv/GetState, not std_srvs/srv/Trigger"),
        (["service", "call", "/x", "std_srvs/srv/SetBool", "{data: [1"], 1, "The values are not valid YAML"),
        (["service", "call", "/x", "std_srvs/srv/SetBool", "{dta: true}"], 1, "'dta' is not a field"),
        (["topic", "hz", "/x", "--window", "0"], 2, "expected a positive integer"),
    ]
    # independent queries that mostly wait out their spin times: four at a time
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(4) as pool:
        answers = list(pool.map(lambda case: ros2(*case[0]), cases))
    for (args, code, message), done in zip(cases, answers):
        assert (done.returncode, message in done.stderr) == (code, True), (args, done.stdout, done.stderr)
        no_traceback(done)

    # echo on a topic that does not exist: it says so and waits (here until --timeout)
    done = ros2("topic", "echo", "/vkd/never", "--timeout", "4", "--spin-time", "2")
    assert "WARNING: topic [/vkd/never] does not appear to be published yet" in done.stderr
    assert done.returncode == 1 and "was never published" in done.stderr and done.stdout == ""
    no_traceback(done)
    # ... or until Ctrl-C, which ends it cleanly
    waiting = procs.start([ROS2, "topic", "echo", "/vkd/never", "--spin-time", "1"])
    wait_for(lambda: "does not appear to be published yet" in procs.log(waiting), 60, what="the waiting message")
    waiting.send_signal(signal.SIGINT)
    log = procs.output(waiting, timeout=30)
    assert waiting.returncode in (0, 130) and "Traceback" not in log, log
