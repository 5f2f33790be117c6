"""``--ros-args --params-file FILE`` for every node, with real files and real node processes: the example
files installed in each package's share folder list every parameter and start their node; a name the
node does not have is refused by name, file and line (exit 2, one line), or only warned about when a
wildcard section shared by several nodes sets it; an ill-typed value is refused naming the parameter and
the type it needs; a file that does not parse is named with its line, in one line, no traceback."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from ament_index_python.packages import get_package_share_directory

from conftest import ROOT, wait_for
from rosclient import Client
from vkd_env.spin import read_params_file
from vkd_env.topics import observation_to_image

ROS2 = str(Path(sys.executable).parent / "ros2")
#: node -> (package, module with its PARAMETERS table)
NODES = {"head_node": ("vkd_policy", "vkd_policy.head_node"), "env_node": ("vkd_env", "vkd_env.env_node"),
         "camera_node": ("vkd_env", "vkd_env.camera_node"), "recorder": ("vkd_train", "vkd_train.nodes.recorder"),
         "player": ("vkd_train", "vkd_train.nodes.player")}
TEACHER = ROOT / "models/teachers/cartpole_seed0.pt"


def example(node: str) -> Path:
    return Path(get_package_share_directory(NODES[node][0])) / "config" / f"{node}.yaml"


def edited(node: str, tmp_path: Path, **values) -> Path:
    """A copy of ``node``'s example file with ``values`` changed."""
    data = yaml.safe_load(example(node).read_text())
    data[node]["ros__parameters"].update(values)
    path = tmp_path / f"{node}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def run(cmd: list[str], tmp_path: Path, timeout: float = 60, **env) -> tuple[int, str]:
    """Run a node that is expected to stop by itself; (exit code, output). One still running after
    ``timeout`` (it took the file) is killed with its process group, so no node outlives the test."""
    log = tmp_path / "run.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=dict(os.environ, **env), start_new_session=True)
    try:
        return proc.wait(timeout=timeout), log.read_text()
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        raise AssertionError(f"still running after {timeout} s: {' '.join(cmd)}\n{log.read_text()[-2000:]}") from None


def one_error_line(code: int, out: str, node: str) -> str:
    assert code == 2, out
    lines = [line for line in out.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"{node}: error: "), out
    assert "Traceback" not in out and "[ERROR]" not in out
    return lines[0]


def ros_run(node: str, *args: str) -> list[str]:
    return [ROS2, "run", NODES[node][0], node, "--ros-args", *args]


# ---------------------------------------------------------------------------------- the example files
@pytest.mark.parametrize("node", NODES)
def test_each_example_file_is_installed_and_sets_every_parameter_at_its_default(node):
    import importlib

    path = example(node)
    assert path.is_file(), f"{path} is not installed (setup.py data_files, then colcon build)"
    table = importlib.import_module(NODES[node][1]).PARAMETERS
    defaults = {row[0]: row[1] for row in table}
    sections = read_params_file(str(path))
    assert list(sections) == [node]
    assert set(sections[node]) == set(defaults)
    values = yaml.safe_load(path.read_text())[node]["ros__parameters"]
    assert values == defaults
    assert all(type(values[k]) is type(v) for k, v in defaults.items())


@pytest.mark.ros
@pytest.mark.slow
def test_head_node_serves_with_its_example_file_and_with_an_edited_copy(procs, tmp_path):
    client = Client("vkd_test_params_head")
    try:
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image, Joy

        from vkd_env.topics import ACTION_QOS

        pub = client.node.create_publisher(Image, "/vkd/observation", QoSProfile(
            depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        answers: list[Joy] = []
        client.node.create_subscription(Joy, "/vkd/action", answers.append, ACTION_QOS)
        obs = np.zeros((4, 84, 84), np.uint8)
        # the installed file (shipped heads), then a copy naming another head and an integer for a number
        for k, path in enumerate([example("head_node"), edited("head_node", tmp_path, head="d8", stack_timeout_s=2)]):
            env = {k: v for k, v in os.environ.items() if k != "VKD_HOME"}
            node = procs.start(ros_run("head_node", "--params-file", str(path)), env=env)
            pub.publish(observation_to_image(obs, 1_000 + k, "test"))
            client.spin_until(lambda: len(answers) > k, 60, f"an answer from the head of {path.name}")
            assert answers[-1].header.frame_id == ("angle", "d8")[k]
            if k == 1:
                got = subprocess.run([ROS2, "param", "get", "/head_node", "stack_timeout_s", "--timeout", "20"],
                                     capture_output=True, text=True, timeout=60)
                assert got.stdout.strip() == "Double value is: 2.0", got.stdout
            node.send_signal(signal.SIGINT)
            assert node.wait(timeout=30) == 0, procs.log(node)
            client.spin(0.5)
    finally:
        client.close()


@pytest.mark.ros
@pytest.mark.slow
def test_env_node_runs_with_an_edited_copy_of_its_example_file(procs, tmp_path):
    client = Client("vkd_test_params_env")
    try:
        path = edited("env_node", tmp_path, seed=7, episodes=1, resend_s=2)  # 2: an integer for a number
        node = procs.start(ros_run("env_node", "--params-file", str(path)))
        while not client.episodes:
            client.spin_until(lambda: client.observations or client.episodes, 30, "an observation")
            if client.episodes:
                break
            n = len(client.observations)
            client.answer(client.observations[-1], 0)
            client.spin_until(lambda: len(client.observations) > n or client.episodes, 10, "a step")
        assert client.episodes[0]["seed"] == "7"
        assert node.wait(timeout=30) == 0, procs.log(node)
        assert "seed 7, episodes 1" in procs.log(node)
    finally:
        client.close()


@pytest.mark.ros
@pytest.mark.slow
def test_camera_node_runs_with_its_example_file(procs, tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(3):
        assert cv2.imwrite(str(folder / f"{k}.png"), np.full((48, 64, 3), 40 * k, np.uint8))
    path = edited("camera_node", tmp_path, source=str(folder), wait_for_subscriber_s=0.0)
    node = procs.start(ros_run("camera_node", "--params-file", str(path)))
    assert node.wait(timeout=60) == 0, procs.log(node)
    assert "publishing folder" in procs.log(node)
    # the installed file itself, with the required source after it (a later -p wins)
    node = procs.start(ros_run("camera_node", "--params-file", str(example("camera_node")), "-p", f"source:={folder}",
                               "-p", "wait_for_subscriber_s:=0.0"))
    assert node.wait(timeout=60) == 0, procs.log(node)


@pytest.mark.ros
@pytest.mark.slow
def test_recorder_and_player_run_with_their_example_files(procs, tmp_path):
    out = tmp_path / "bag"
    recorder = procs.start(ros_run("recorder", "--params-file", str(example("recorder")), "-p", f"teacher:={TEACHER}",
                                   "-p", f"out:={out}", "-p", "episodes:=1"))
    wait_for(lambda: "recording" in procs.log(recorder) or recorder.poll() is not None, 60, what="the recorder")
    env = procs.start(ros_run("env_node", "--params-file", str(example("env_node")), "-p", "episodes:=1",
                              "-p", "seed:=3"))
    assert recorder.wait(timeout=180) == 0, procs.log(recorder)
    assert env.wait(timeout=60) == 0, procs.log(env)
    from vkd_train.bags import dataset

    assert dataset.load(out).n_episodes == 1
    head = procs.start(ros_run("head_node", "--params-file", str(example("head_node")),
                               "-p", "head:=teacher"), env={k: v for k, v in os.environ.items() if k != "VKD_HOME"})
    player = procs.start(ros_run("player", "--params-file", str(example("player")), "-p", f"bag:={out}"))
    assert player.wait(timeout=180) == 0, procs.log(player)
    assert "action agreement with the teacher 1.0000" in procs.log(player), procs.log(player)
    head.send_signal(signal.SIGINT)
    assert head.wait(timeout=30) == 0


# ---------------------------------------------------------------------------------- mistakes in a file
def params_file(tmp_path: Path, node: str, lines: str, name: str = "params.yaml") -> Path:
    path = tmp_path / name
    path.write_text(f"{node}:\n  ros__parameters:\n{lines}")
    return path


# a valid value first, then the unknown name on line 4
VALID = {"head_node": "head: d8", "env_node": "seed: 3", "camera_node": "loop: false", "recorder": "episodes: 1",
         "player": "mode: rate"}


@pytest.mark.ros
@pytest.mark.parametrize("node", NODES)
def test_an_unknown_parameter_in_the_nodes_section_is_refused_by_name_file_and_line(node, tmp_path):
    path = params_file(tmp_path, node, f"    {VALID[node]}\n    bogus_name: 1\n")
    line = one_error_line(*run(ros_run(node, "--params-file", str(path)), tmp_path), node)
    assert f"unknown parameter bogus_name (params file {path} line 4)" in line, line


@pytest.mark.ros
def test_a_misspelt_parameter_gets_a_suggestion_and_an_unknown_p_is_refused_too(tmp_path):
    path = params_file(tmp_path, "env_node", "    resend: 2.0\n")
    line = one_error_line(*run(ros_run("env_node", "--params-file", str(path)), tmp_path), "env_node")
    assert "unknown parameter resend (params file" in line and "did you mean resend_s?" in line, line
    line = one_error_line(*run(ros_run("env_node", "-p", "sede:=3"), tmp_path), "env_node")
    assert "unknown parameter sede (-p; did you mean seed?)" in line, line


ILL_TYPED = [("head_node", "stack_timeout_s", '"fast"', "has type str, expected a number"),
             ("env_node", "resend_s", '"fast"', "has type str, expected a number"),
             ("env_node", "seed", "1.5", "has type float, expected an integer"),
             ("camera_node", "loop", "3", "has type int, expected a bool"),
             ("recorder", "block_steps", '"many"', "has type str, expected an integer"),
             ("player", "rate_hz", "true", "has type bool, expected a number")]


@pytest.mark.ros
@pytest.mark.parametrize("node,name,value,says", ILL_TYPED, ids=[f"{n}-{p}" for n, p, _, _ in ILL_TYPED])
def test_an_ill_typed_value_is_refused_naming_the_parameter_and_its_type(node, name, value, says, tmp_path):
    path = params_file(tmp_path, node, f"    {name}: {value}\n")
    line = one_error_line(*run(ros_run(node, "--params-file", str(path)), tmp_path), node)
    assert line.startswith(f"{node}: error: parameter {name}=") and says in line, line
    assert f"(from params file {path} line 3)" in line, line


BROKEN = {
    "yaml": ("head_node:\n  ros__parameters:\n    head: [d8\n    env: cartpole\n", "line 4, column"),
    "outside": ("env_node:\n  seed: 3\n", "line 2: seed is outside ros__parameters"),
    "mixed_list": ("env_node:\n  ros__parameters:\n    seed: [1, \"a\"]\n", "line_num 3"),
    "top_level": ("- env_node\n", "line 1: expected a mapping"),
    "empty_mapping": ("env_node:\n  ros__parameters:\n    env: {}\n", "line 3: parameter env: an empty mapping"),
    "twice": ("env_node:\n  ros__parameters:\n    seed: 1\n    seed: 2\n", "line 4: parameter seed is set twice"),
}


@pytest.mark.ros
@pytest.mark.parametrize("kind", [*BROKEN, "missing"])
def test_a_file_that_does_not_parse_is_named_with_its_line_in_one_line(kind, tmp_path):
    path = tmp_path / f"{kind}.yaml"
    if kind != "missing":
        path.write_text(BROKEN[kind][0])
    line = one_error_line(*run(ros_run("env_node", "--params-file", str(path)), tmp_path), "env_node")
    assert f"params file {path}" in line, line
    assert (BROKEN[kind][1] if kind != "missing" else "cannot be read (No such file or directory)") in line, line


@pytest.mark.ros
@pytest.mark.slow
def test_a_shared_file_with_a_wildcard_section_warns_about_names_a_node_lacks(procs, tmp_path):
    path = tmp_path / "shared.yaml"
    path.write_text("/**:\n  ros__parameters:\n    env: cartpole\n    head: d8\n"
                    "env_node:\n  ros__parameters:\n    autostart: false\n")
    node = procs.start(ros_run("env_node", "--params-file", str(path), "--params-file", str(example("head_node"))))
    wait_for(lambda: "autostart is false" in procs.log(node), 60, what="env_node up")
    assert "ignored: head (" in procs.log(node) and "section /**" in procs.log(node), procs.log(node)
    assert f"params file {example('head_node')} sets nothing for /env_node" in procs.log(node)  # the wrong file
    assert node.poll() is None
    node.send_signal(signal.SIGINT)
    assert node.wait(timeout=30) == 0
