"""Namespaces: two env/head pairs in ``/a`` and ``/b`` on one ROS domain at once.

Every vkd topic and service is relative, so ``-r __ns:=/a`` moves a node's whole contract to
``/a/vkd/...``. Each pair must drive its own episodes exactly as in-process evaluation does (per step:
observation hash, logits, action), and nothing of one pair may reach the other: the pairs serve
different heads (the Angle head in ``/a``, D8 in ``/b``, each stamping its answers with its head's
name) on different seeds, and a listener in the root namespace sees no vkd traffic at all.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from steptrace import action_shares, assert_same_steps, ros_trace
from vkd_policy import load_policy, paths
from vkd_train.launch.processes import check_namespace, namespace_args, private_domain
from vkd_train.learn.evaluation import trace

ENV = "acrobot"
PAIRS = {"/a": ("angle", 41), "/b": ("d8", 42)}  # namespace -> (head, seed)


@pytest.mark.ros
@pytest.mark.slow
def test_two_pairs_in_namespaces_each_equal_in_process_and_never_cross():
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import Image, Joy

    from vkd_env.topics import ACTION_QOS, OBS_SUB_QOS

    domain = private_domain()  # both pairs on this one domain: only the namespaces keep them apart
    teacher = paths.default_teacher_path(ENV)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    spy = Node("root_spy", context=context)  # root namespace: /vkd/observation, /vkd/action
    heard: list[str] = []
    spy.create_subscription(Image, "vkd/observation", lambda m: heard.append("observation"), OBS_SUB_QOS)
    spy.create_subscription(Joy, "vkd/action", lambda m: heard.append("action"), ACTION_QOS)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(spy)

    def run(ns: str):
        head, seed = PAIRS[ns]
        return ros_trace(ENV, head, teacher, paths.default_head_path(ENV, head), 2, seed=seed,
                         namespace=ns, domain=domain)

    try:
        with ThreadPoolExecutor(2) as pool:
            futures = {ns: pool.submit(run, ns) for ns in PAIRS}
            topics, root_publishers = set(), 0  # the graph while the pairs run
            while not all(f.done() for f in futures.values()):
                executor.spin_once(timeout_sec=0.1)
                topics |= {name for name, _ in spy.get_topic_names_and_types()}
                root_publishers = max(root_publishers, spy.count_publishers("/vkd/observation")
                                      + spy.count_publishers("/vkd/action"))
            results = {ns: f.result() for ns, f in futures.items()}
    finally:
        executor.shutdown()
        spy.destroy_node()
        rclpy.shutdown(context=context)

    stamps = {}
    for ns, (episodes, got, _, head_diag) in results.items():
        head, seed = PAIRS[ns]
        ckpt = paths.default_head_path(ENV, head)
        want = trace(load_policy(ckpt, teacher=teacher), ENV, len(episodes), seed=seed, first=episodes.start)
        assert sorted(action_shares(want, 3))[-2] >= 0.2, f"{head}: the frames must decide the action"
        assert_same_steps(got, want, what=f"{head} in {ns}")
        assert {s["head"] for s in got} == {head}, f"{ns} heard answers of another head"
        assert head_diag["head"] == head  # the loop's diagnostics are its own namespace's (a/vkd/head_node)
        stamps[ns] = {s["stamp"] for s in got}
    assert not stamps["/a"] & stamps["/b"]
    assert heard == [], f"the root namespace heard {len(heard)} vkd messages"
    for ns in PAIRS:
        assert f"{ns}/vkd/observation" in topics and f"{ns}/vkd/action" in topics, sorted(topics)
    assert root_publishers == 0


@pytest.mark.parametrize("text,want", [("robot1", "/robot1"), ("/robot1/", "/robot1"), ("/a/b_2", "/a/b_2"),
                                       ("", "/"), ("/", "/")])
def test_namespace_forms(text, want):
    assert check_namespace(text) == want
    assert namespace_args(text) == ([] if want == "/" else ["-r", f"__ns:={want}"])


@pytest.mark.parametrize("bad", ["1robot", "/a b", "/a/-x", "/a//b", "//", "/__x"])
def test_bad_namespace_is_a_clear_error(bad):
    from vkd_env.errors import VkdError

    with pytest.raises(VkdError, match="is not a ROS namespace"):
        check_namespace(bad)


@pytest.mark.ros
@pytest.mark.slow
def test_vkd_launch_runs_a_robot_in_its_namespace_on_the_shells_domain_until_ctrl_c(procs):
    import shutil
    import signal

    import rclpy
    from rclpy.node import Node

    from conftest import wait_for

    proc = procs.start([shutil.which("vkd"), "launch", "--env", ENV, "--head", "d8", "--namespace", "/r1"])
    context = rclpy.Context()
    rclpy.init(context=context)  # this shell's (the test run's) domain: vkd launch is on it too
    node = Node("launch_probe", context=context)
    try:
        wait_for(lambda: "episode 0: return" in procs.log(proc), 120, what="the first episode")
        wait_for(lambda: node.count_publishers("/r1/vkd/action") == 1 and node.count_publishers("/vkd/action") == 0,
                 20, what="the head's answers on /r1/vkd/action")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0, procs.log(proc)
        wait_for(lambda: node.count_publishers("/r1/vkd/action") == 0, 20, what="the head to be gone")
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
    log = procs.log(proc)
    assert "vkd launch: stopped after" in log and "Traceback" not in log, log
    assert "/r1/vkd/observation -> /r1/head_node -> /r1/vkd/action" in log


FAKE_ROS2 = """#!/bin/sh
# stands in for `ros2 run ...`: a node that never comes up (discovery never completes)
echo $$ >> "$(dirname "$0")/pids"
exec sleep 300
"""


@pytest.mark.ros
def test_ctrl_c_while_vkd_launch_waits_for_its_nodes_ends_it_at_once(procs, tmp_path):
    """Start-up waits up to a minute for each discovery step; a Ctrl-C there ends the launch (exit 0, no
    traceback) and the processes it started, instead of being held until the wait times out."""
    import os
    import shutil
    import signal
    import time

    from conftest import wait_for

    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "ros2").write_text(FAKE_ROS2)
    (bin_dir / "ros2").chmod(0o755)
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    proc = procs.start([shutil.which("vkd"), "launch", "--env", ENV, "--head", "d8"], env=env)
    wait_for(lambda: (bin_dir / "pids").is_file(), 60, what="vkd launch to start its env_node")
    time.sleep(1.0)  # inside the wait for the env_node to be discovered
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30) == 0, procs.log(proc)
    log = procs.log(proc)
    assert "stopped while waiting for the env_node to be discovered (a stop signal); the nodes it started are " \
           "ended, their logs in " in log, log
    assert "Traceback" not in log, log
    logs = Path(log.split("their logs in ")[1].split()[0])
    assert logs.is_dir() and any(logs.iterdir()), log  # kept: a stuck start-up is what they explain
    shutil.rmtree(logs)
    for pid in (bin_dir / "pids").read_text().split():
        wait_for(lambda: not os.path.exists(f"/proc/{pid}") or "zombie" in _state(pid), 10, what=f"process {pid} ended")


def _state(pid: str) -> str:
    try:
        return open(f"/proc/{pid}/status").read().lower()
    except OSError:
        return "zombie"


BAD_REMAPS = ["__ns:=/a//b", "__ns:=a", "__ns:=/1a", "__ns:=/a/", "__node:=bad-name", "vkd/action:=/a b"]


@pytest.mark.ros
@pytest.mark.parametrize("node", ["head_node", "env_node"])
@pytest.mark.parametrize("remap", BAD_REMAPS)
def test_a_bad_remap_is_refused_in_one_line_with_exit_code_2(node, remap):
    import subprocess
    import sys
    from pathlib import Path

    package = "vkd_policy" if node == "head_node" else "vkd_env"
    done = subprocess.run([str(Path(sys.executable).parent / "ros2"), "run", package, node, "--ros-args", "-r", remap],
                          capture_output=True, text=True, timeout=120)
    out = done.stdout + done.stderr
    assert done.returncode == 2 and "Traceback" not in out, out
    assert [line for line in done.stderr.splitlines() if line.startswith(f"{node}: error: ")], out


@pytest.mark.ros
@pytest.mark.slow
def test_one_topic_remapped_on_both_nodes_still_drives_the_loop(procs):
    """``-r vkd/action:=cmd/act`` on env_node and head_node (in a namespace): the answers flow on
    /rm/cmd/act, none on /rm/vkd/action, and the env steps."""
    import shutil

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node

    from conftest import wait_for

    ros2 = shutil.which("ros2")
    remap = ["-r", "__ns:=/rm", "-r", "vkd/action:=cmd/act"]
    env = procs.start([ros2, "run", "vkd_env", "env_node", "--ros-args", *remap, "-p", "env:=acrobot"])
    head = procs.start([ros2, "run", "vkd_policy", "head_node", "--ros-args", *remap, "-p", "head:=d8",
                        "-p", "env:=acrobot"])
    context = rclpy.Context()
    rclpy.init(context=context)
    node = Node("remap_probe", context=context)
    steps: list[int] = []
    node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: steps.extend(
        int(kv.value) for s in m.status if s.name == "rm/vkd/env_node" for kv in s.values if kv.key == "steps"), 10)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        def stepped():
            executor.spin_once(timeout_sec=0.1)
            return len(steps) >= 2 and steps[-1] > max(steps[0], 20)  # the first report may come before any step
        try:
            wait_for(stepped, 120, what="the remapped loop to step")
        except AssertionError as error:
            raise AssertionError(f"{error}; steps seen {steps[-3:]}\n{procs.log(env)[-1500:]}\n{procs.log(head)[-1500:]}")
        # the probe's own graph discovery of head_node can lag behind the loop under load (a CI run saw 0 here
        # after the env had stepped): wait for it, then check nothing publishes on the unremapped name
        wait_for(lambda: node.count_publishers("/rm/cmd/act") == 1, 30, what="the probe to see head_node on /rm/cmd/act")
        assert node.count_publishers("/rm/vkd/action") == 0
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
