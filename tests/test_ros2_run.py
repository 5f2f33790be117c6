"""``ros2 run``: the project's stand-in resolves through the ament index, passes arguments,
forwards signals and returns the child's exit code; the node's parameters are read by another process."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import wait_for

GET_PARAM = r"""
import sys, rclpy
from rcl_interfaces.srv import GetParameters
rclpy.init()
node = rclpy.create_node("vkd_test_param_reader")
client = node.create_client(GetParameters, "/head_node/get_parameters")
assert client.wait_for_service(timeout_sec=20), "no parameter service"
future = client.call_async(GetParameters.Request(names=[sys.argv[1]]))
rclpy.spin_until_future_complete(node, future, timeout_sec=10)
print("VALUE", future.result().values[0].string_value)
"""


def _ros2() -> str:
    return str(Path(sys.executable).parent / "ros2")


@pytest.mark.ros
@pytest.mark.slow
def test_head_node_parameter_is_readable_from_another_process(procs, tmp_path):
    # an empty VKD_HOME: no checkpoints, so the node must start unconfigured and say what is missing
    env = dict(os.environ, VKD_HOME=str(tmp_path))
    node = procs.start([_ros2(), "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=angle"], env=env)
    reader = procs.python(GET_PARAM, "head")
    out = procs.output(reader, timeout=60)
    assert "VALUE angle" in out, out
    assert node.poll() is None, "head_node must keep running while unconfigured"
    node.send_signal(signal.SIGINT)
    log = procs.output(node, timeout=20)
    assert node.returncode == 0, log
    assert "missing teacher checkpoint" in log  # it says what is missing and how to get it
    assert "vkd teacher" in log


def _fake_prefix(tmp_path: Path, script: str) -> dict:
    """A one-package ament prefix whose executable is ``script``: tests ros2 run's own logic."""
    prefix = tmp_path / "prefix"
    (prefix / "share" / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
    (prefix / "share" / "ament_index" / "resource_index" / "packages" / "fakepkg").touch()
    exe = prefix / "lib" / "fakepkg" / "tool"
    exe.parent.mkdir(parents=True)
    exe.write_text(f"#!{sys.executable}\n{script}")
    exe.chmod(0o755)
    return dict(os.environ, AMENT_PREFIX_PATH=str(prefix))


def test_ros2_run_passes_arguments_and_returns_the_exit_code(tmp_path):
    env = _fake_prefix(tmp_path, "import sys; print('ARGS', sys.argv[1:]); sys.exit(7)")
    done = subprocess.run([_ros2(), "run", "fakepkg", "tool", "a", "--ros-args", "-p", "x:=1"],
                          env=env, capture_output=True, text=True, timeout=30)
    assert done.returncode == 7
    assert "ARGS ['a', '--ros-args', '-p', 'x:=1']" in done.stdout


@pytest.mark.ros
def test_ros2_run_forwards_sigterm_to_the_child(tmp_path, procs):
    marker = tmp_path / "got_sigterm"
    env = _fake_prefix(tmp_path, (
        "import signal, sys, time\n"
        f"def h(*_):\n    open({str(marker)!r}, 'w').write('yes'); sys.exit(5)\n"
        "signal.signal(signal.SIGTERM, h)\nprint('READY', flush=True)\ntime.sleep(60)\n"))
    proc = procs.start([_ros2(), "run", "fakepkg", "tool"], env=env)
    wait_for(lambda: "READY" in procs.log(proc), 20, what="the tool to start")
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 5
    assert marker.read_text() == "yes"


def test_ros2_run_explains_unknown_package_and_executable(tmp_path):
    env = _fake_prefix(tmp_path, "pass")
    done = subprocess.run([_ros2(), "run", "nopkg", "tool"], env=env, capture_output=True, text=True)
    assert done.returncode != 0 and "Package 'nopkg' not found" in done.stderr
    done = subprocess.run([_ros2(), "run", "fakepkg", "nope"], env=env, capture_output=True, text=True)
    assert done.returncode != 0 and "No executable found" in done.stderr and "tool" in done.stderr


def test_other_verbs_say_what_to_use_instead():
    done = subprocess.run([_ros2(), "bag", "info", "x"], capture_output=True, text=True)
    assert done.returncode == 2
    assert "not available here" in done.stderr and "vkd bag" in done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.ros
@pytest.mark.slow
def test_ros2_param_set_is_refused_with_reason_for_invalid_head(procs, tmp_path):
    node = procs.start([_ros2(), "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=d8"],
                       env=dict(os.environ, VKD_HOME=str(tmp_path)))
    done = subprocess.run([_ros2(), "param", "set", "/head_node", "head", "bogus", "--timeout", "20"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 1 and "not one of" in done.stdout, done.stdout + done.stderr
    done = subprocess.run([_ros2(), "param", "get", "/head_node", "head", "--timeout", "20"],
                          capture_output=True, text=True, timeout=60)
    assert "String value is: d8" in done.stdout
    wait_for(lambda: node.poll() is None, what="head_node alive")
