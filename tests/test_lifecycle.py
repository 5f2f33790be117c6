"""head_node and env_node as managed (lifecycle) nodes, real processes driven through the standard
lifecycle services (``<node>/get_state``, ``change_state``, ``get_available_transitions``,
``transition_event``) from a test rclpy client: autostart serves, deactivate stops answering (frames
counted as ignored) without dying, activate answers again with the policy's own actions, autostart:=false
answers nothing until configured and activated, a bad checkpoint keeps the node unconfigured with the
reason, cleanup frees, a transition the state does not allow is refused and logged, shutdown exits 0;
env_node pauses (no step, no resend) while inactive and logs each episode's return and length."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lifecycle_msgs.msg import Transition, TransitionEvent
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, JointState, Joy
from std_srvs.srv import Trigger

from conftest import wait_for
from models import _frames, make_models
from rosclient import Client
from vkd_env.topics import ACTION_QOS, EPISODE_SUB_QOS, observation_to_image, stamp_to_ns
from vkd_policy import load_policy

pytestmark = [pytest.mark.ros, pytest.mark.slow]

ROS2 = str(Path(sys.executable).parent / "ros2")


class LifecycleClient(Client):
    """Publishes observations, collects actions, transitions and diagnostics, and calls lifecycle services."""

    def __init__(self):
        super().__init__("vkd_test_lifecycle_client")
        self.obs_pub = self.node.create_publisher(Image, "/vkd/observation", QoSProfile(
            depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.answers: list[Joy] = []
        self.node.create_subscription(Joy, "/vkd/action", self.answers.append, ACTION_QOS)
        self.status: dict[str, DiagnosticStatus] = {}
        self.node.create_subscription(DiagnosticArray, "/diagnostics",
                                      lambda m: self.status.update({s.name: s for s in m.status}), 10)
        self.events: dict[str, list[tuple[str, str]]] = {}
        self.transitions: list[JointState] = []
        self.node.create_subscription(JointState, "/vkd/transition", self.transitions.append, EPISODE_SUB_QOS)
        self._clients = {}

    def watch(self, node: str) -> None:
        """Collect ``node``'s transition events as (start, goal) labels."""
        self.events[node] = []
        self.node.create_subscription(TransitionEvent, f"{node}/transition_event", lambda m: self.events[node].append(
            (m.start_state.label, m.goal_state.label)), 10)

    def call(self, srv_type, name: str, request, timeout: float = 30.0):
        client = self._clients.get(name)
        if client is None:
            client = self._clients[name] = self.node.create_client(srv_type, name)
        self.spin_until(client.service_is_ready, timeout, f"service {name}")
        future = client.call_async(request)
        self.spin_until(future.done, timeout, f"an answer from {name}")
        return future.result()

    def state(self, node: str) -> str:
        return self.call(GetState, f"{node}/get_state", GetState.Request()).current_state.label

    def change(self, node: str, label: str) -> bool:
        return self.call(ChangeState, f"{node}/change_state",
                         ChangeState.Request(transition=Transition(label=label))).success

    def change_by_id(self, node: str, transition_id: int) -> bool:
        return self.call(ChangeState, f"{node}/change_state",
                         ChangeState.Request(transition=Transition(id=transition_id))).success

    def available(self, node: str) -> list[str]:
        result = self.call(GetAvailableTransitions, f"{node}/get_available_transitions",
                           GetAvailableTransitions.Request())
        return [t.transition.label for t in result.available_transitions]

    def diag(self, name: str = "vkd/head_node") -> dict[str, str]:
        return self.diagnostics.get(name, {})

    def ask(self, obs: np.ndarray, stamp_ns: int, timeout: float = 30.0) -> Joy:
        before = len(self.answers)
        self.obs_pub.publish(observation_to_image(obs, stamp_ns, "test"))
        self.spin_until(lambda: len(self.answers) > before, timeout, f"an answer to {stamp_ns}")
        assert len(self.answers) == before + 1
        return self.answers[-1]

    def unanswered(self, obs: np.ndarray, stamp_ns: int, ignored: int) -> None:
        """Publish ``obs``: no answer comes, and head_node's diagnostics count it as the ``ignored``-th."""
        before = len(self.answers)
        self.obs_pub.publish(observation_to_image(obs, stamp_ns, "test"))
        self.spin_until(lambda: int(self.diag().get("ignored", -1)) >= ignored, 20, f"{ignored} frames ignored")
        self.spin(0.3)
        assert len(self.answers) == before, "an observation was answered while not active"
        assert int(self.diag()["ignored"]) == ignored


@pytest.fixture
def client():
    c = LifecycleClient()
    yield c
    c.close()


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    return make_models(tmp_path_factory.mktemp("home"), heads=("d8",))


@pytest.fixture(scope="module")
def frames(home):
    """CartPole observations on which the test head picks both actions, and the head's logits for them."""
    policy = load_policy(home / "models/heads/cartpole_seed0_d8.pt", teacher=home / "models/teachers/cartpole_seed0.pt")
    obs = _frames(policy, "cartpole", 48, seed=3)[::4]
    logits = policy.logits(obs)
    assert set(logits.argmax(1).tolist()) == {0, 1}, "the frames must make the head pick both actions"
    return obs, logits


def start_head(procs, home, *params: str):
    args = [ROS2, "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=d8"]
    for p in params:
        args += ["-p", p]
    return procs.start(args, env=dict(os.environ, VKD_HOME=str(home)))


def assert_policy_answers(client: LifecycleClient, frames, first_stamp: int) -> None:
    """Each frame answered once, with the policy's own logits and action."""
    obs, logits = frames
    for k in range(len(obs)):
        a = client.ask(obs[k], first_stamp + k)
        assert stamp_to_ns(a.header.stamp) == first_stamp + k and a.header.frame_id == "d8"
        np.testing.assert_allclose(a.axes, logits[k], rtol=1e-5, atol=1e-5, err_msg=f"frame {k}")
        assert list(a.buttons) == [int(np.argmax(logits[k]))], f"frame {k}"


def test_autostart_serves_deactivate_ignores_activate_answers_again_and_shutdown_exits_0(procs, client, home, frames):
    node = start_head(procs, home)
    client.watch("/head_node")
    assert client.state("/head_node") == "active"  # autostart: configure -> activate, no call needed
    assert sorted(client.available("/head_node")) == ["deactivate", "shutdown"]
    obs, _ = frames
    assert_policy_answers(client, (obs[:2], frames[1][:2]), 1_000)

    assert client.change("/head_node", "deactivate")
    assert client.state("/head_node") == "inactive"
    for k in range(3):  # unanswered, counted as ignored on /diagnostics
        client.unanswered(obs[k], 2_000 + k, ignored=k + 1)
    client.spin_until(lambda: client.diag().get("state") == "inactive", 10, "state inactive on /diagnostics")
    assert client.status["vkd/head_node"].message.startswith("inactive:")
    assert node.poll() is None

    assert client.change("/head_node", "activate")
    assert_policy_answers(client, frames, 3_000)  # every action the policy's, on frames whose action varies

    # the hot swap keeps working while active: a refused head leaves d8 serving
    refused = subprocess.run([ROS2, "param", "set", "/head_node", "head", "amplitude", "--timeout", "20"],
                             capture_output=True, text=True, timeout=60, env=dict(os.environ, VKD_HOME=str(home)))
    assert refused.returncode == 1 and "missing head checkpoint" in refused.stdout, refused.stdout
    assert client.ask(obs[0], 4_000).header.frame_id == "d8"

    # a transition the state does not allow: refused, logged with what is allowed, the node goes on
    assert not client.change("/head_node", "cleanup")
    assert not client.change_by_id("/head_node", Transition.TRANSITION_CONFIGURE)
    assert not client.change("/head_node", "no_such_transition")
    assert client.state("/head_node") == "active" and node.poll() is None
    wait_for(lambda: "transition cleanup refused: not allowed from state active (allowed: deactivate, shutdown)"
             in procs.log(node), 10, what="the refusal in the log")
    assert client.ask(obs[1], 4_001).header.frame_id == "d8"

    assert client.change("/head_node", "shutdown")
    assert node.wait(timeout=30) == 0
    log = procs.log(node)
    assert "Traceback" not in log and "FATAL" not in log, log
    events = client.events["/head_node"]
    client.spin_until(lambda: ("shuttingdown", "finalized") in events, 10, f"the shutdown event in {events}")
    for step in (("active", "deactivating"), ("deactivating", "inactive"), ("inactive", "activating"),
                 ("activating", "active"), ("active", "shuttingdown")):
        assert step in events, (step, events)


def test_autostart_false_answers_nothing_until_configured_and_activated_and_cleanup_frees(procs, client, home, frames):
    node = start_head(procs, home, "autostart:=false")
    assert client.state("/head_node") == "unconfigured"
    assert sorted(client.available("/head_node")) == ["configure", "shutdown"]
    obs, _ = frames
    client.unanswered(obs[0], 10, ignored=1)
    assert client.diag()["state"] == "unconfigured"

    assert not client.change("/head_node", "activate")  # not from unconfigured: refused with the reason
    assert client.state("/head_node") == "unconfigured"
    wait_for(lambda: "transition activate refused: not allowed from state unconfigured (allowed: configure, shutdown)"
             in procs.log(node), 10, what="the refusal in the log")

    assert client.change("/head_node", "configure")
    assert client.state("/head_node") == "inactive"
    client.unanswered(obs[1], 11, ignored=2)  # loaded, still not answering
    assert client.change("/head_node", "activate")
    assert_policy_answers(client, frames, 100)

    assert client.change("/head_node", "deactivate") and client.change("/head_node", "cleanup")
    assert client.state("/head_node") == "unconfigured"
    client.unanswered(obs[2], 200, ignored=3)
    assert "policy freed" in procs.log(node)
    assert client.change("/head_node", "configure") and client.change("/head_node", "activate")
    assert client.ask(obs[3], 300).header.frame_id == "d8"
    assert node.poll() is None
    node.send_signal(signal.SIGINT)  # a stop while active: the shutdown transition, exit 0
    assert node.wait(timeout=30) == 0
    assert "lifecycle: shutdown: active -> finalized" in procs.log(node)


def test_configure_with_a_bad_checkpoint_stays_unconfigured_with_the_reason(procs, client, home, frames, tmp_path):
    bad = tmp_path / "truncated_head.pt"
    raw = (home / "models/heads/cartpole_seed0_d8.pt").read_bytes()
    bad.write_bytes(raw[: len(raw) // 2])
    node = start_head(procs, home, "autostart:=false", f"head_checkpoint:={bad}")
    assert not client.change("/head_node", "configure")
    assert client.state("/head_node") == "unconfigured"
    client.spin_until(lambda: client.status.get("vkd/head_node") is not None and
                      client.status["vkd/head_node"].level == DiagnosticStatus.ERROR, 10, "the reason on /diagnostics")
    assert "truncated_head.pt" in client.status["vkd/head_node"].message
    wait_for(lambda: "configure failed, staying unconfigured" in procs.log(node), 10, what="the reason in the log")
    assert "truncated_head.pt" in procs.log(node)
    obs, _ = frames
    client.unanswered(obs[0], 1, ignored=1)
    # unconfigured and not autostarting: a parameter is configuration, checked by the next configure
    done = subprocess.run([ROS2, "param", "set", "/head_node", "head_checkpoint", str(home / "models/heads/cartpole_seed0_d8.pt"),
                           "--timeout", "20"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    assert client.state("/head_node") == "unconfigured"
    assert client.change("/head_node", "configure") and client.change("/head_node", "activate")
    assert_policy_answers(client, (obs[:3], frames[1][:3]), 10)
    client.spin_until(lambda: client.status["vkd/head_node"].level == DiagnosticStatus.OK, 10, "the error cleared")
    assert client.change("/head_node", "shutdown")
    assert node.wait(timeout=30) == 0


# ---------------------------------------------------------------------------------- env_node
def start_env(procs, *params: str):
    args = [ROS2, "run", "vkd_env", "env_node", "--ros-args"]
    for p in params:
        args += ["-p", p]
    return procs.start(args)


def test_env_node_pauses_while_inactive_resumes_with_the_same_observation_and_cleanup_aborts(procs, client):
    node = start_env(procs, "resend_s:=0.3", "seed:=4")
    client.watch("/env_node")
    client.spin_until(lambda: client.observations, 30, "the first observation")
    assert client.state("/env_node") == "active"
    first = client.observations[0]
    assert first.header.frame_id == "vkd/cartpole/0/0"

    assert client.change("/env_node", "deactivate")
    client.spin(0.3)  # a copy re-sent just before the pause is on its way
    copies = client.copies[stamp_to_ns(first.header.stamp)]
    client.answer(first, 1)  # paused: no step, the action counted as ignored
    client.spin_until(lambda: client.diag("vkd/env_node").get("ignored") == "1", 10, "the action counted as ignored")
    client.spin(1.2)  # four resend periods: nothing is re-sent while paused
    assert client.copies[stamp_to_ns(first.header.stamp)] == copies and len(client.observations) == 1
    assert client.transitions == [] and client.diag("vkd/env_node")["steps"] == "0"
    assert client.diag("vkd/env_node")["state"] == "inactive"
    reset = client.call(Trigger, "/vkd/reset", Trigger.Request())
    assert not reset.success and "inactive" in reset.message

    assert client.change("/env_node", "activate")  # the pending observation again, same stamp
    client.spin_until(lambda: client.copies[stamp_to_ns(first.header.stamp)] > copies, 10, "the observation re-sent")
    client.answer(first, 1)
    client.spin_until(lambda: len(client.observations) == 2 and client.transitions, 10, "the step")
    assert client.transitions[0].velocity[0] == 1.0 and client.observations[1].header.frame_id == "vkd/cartpole/0/1"

    # cleanup ends the episode under way (reported aborted); the next configure starts the next episode
    assert client.change("/env_node", "deactivate") and client.change("/env_node", "cleanup")
    client.spin_until(lambda: client.episodes, 10, "the aborted episode's result")
    assert client.episodes[0]["aborted"] == "true" and client.episodes[0]["length"] == "1"
    assert client.state("/env_node") == "unconfigured"
    assert client.change("/env_node", "configure") and client.change("/env_node", "activate")
    client.spin_until(lambda: len(client.observations) == 3, 10, "the next episode's observation")
    assert client.observations[2].header.frame_id == "vkd/cartpole/1/0"

    # play the episode out: its return and length are logged at INFO
    while len(client.episodes) < 2:
        client.answer(client.observations[-1], 0)
        n = len(client.observations)
        client.spin_until(lambda: len(client.observations) > n or len(client.episodes) == 2, 10, "a step")
    result = client.episodes[1]
    line = f"episode 1 (seed 5): return {float(result['return']):g} in {result['length']} steps"
    wait_for(lambda: line in procs.log(node),
             10, what="the episode's log line")
    assert re.search(r"\[INFO\] \[[\d.]+\] \[env_node\]: episode 1 \(seed 5\): return \d+ in \d+ steps", procs.log(node))
    assert not client.change("/env_node", "configure")  # active: not allowed, refused, still serving
    assert client.change("/env_node", "shutdown")
    assert node.wait(timeout=30) == 0
    assert "Traceback" not in procs.log(node)


def test_env_node_with_autostart_false_publishes_nothing_until_activated(procs, client):
    node = start_env(procs, "autostart:=false")
    assert client.state("/env_node") == "unconfigured"
    client.spin(1.5)
    assert client.observations == []
    assert client.change("/env_node", "configure")
    client.spin(1.0)
    assert client.observations == [] and client.state("/env_node") == "inactive"
    assert client.change("/env_node", "activate")
    client.spin_until(lambda: client.observations, 10, "the first observation")
    assert client.observations[0].header.frame_id == "vkd/cartpole/0/0"
    node.send_signal(signal.SIGTERM)
    assert node.wait(timeout=30) == 0


# ---------------------------------------------------------------------------------- switching heads
def param_set(name: str, value: str) -> subprocess.CompletedProcess:
    return subprocess.run([ROS2, "param", "set", "/head_node", name, value, "--timeout", "20"],
                          capture_output=True, text=True, timeout=60)


def test_switching_heads_is_one_param_set_while_active_and_a_pinned_checkpoint_says_how(procs, client, frames, tmp_path):
    """The shipped heads, and a user's own in heads_dir (both layouts): ``head`` alone switches; an explicit
    head_checkpoint pins one file, and setting ``head`` alone then says how to switch in one command."""
    import shutil

    from conftest import ROOT

    shipped = ROOT / "models" / "heads"
    runs = tmp_path / "runs"
    for head in ("angle", "d8"):  # vkd distill --out runs/<head> layout
        (runs / head).mkdir(parents=True)
        shutil.copy(shipped / f"cartpole_seed0_{head}.pt", runs / head / "best.pt")
    shutil.copy(shipped / "cartpole_seed0_d16.pt", runs / "cartpole_seed0_d16.pt")  # the shipped layout
    teacher = ROOT / "models/teachers/cartpole_seed0.pt"
    ref = {h: load_policy(p, teacher=teacher) for h, p in
           (("angle", runs / "angle/best.pt"), ("d8", runs / "d8/best.pt"), ("d16", runs / "cartpole_seed0_d16.pt"))}
    env = {k: v for k, v in os.environ.items() if k != "VKD_HOME"}  # the checkout's shipped models
    node = procs.start([ROS2, "run", "vkd_policy", "head_node", "--ros-args", "-p", "head:=angle",
                        "-p", f"heads_dir:={runs}"], env=env)
    obs, _ = frames
    stamp = iter(range(1, 10_000))

    def serves(head: str) -> None:
        for k in (0, 1):
            a = client.ask(obs[k], next(stamp))
            assert a.header.frame_id == head
            np.testing.assert_allclose(a.axes, ref[head].logits(obs[k])[0], rtol=1e-5, atol=1e-5)

    serves("angle")
    for head in ("d8", "d16", "angle"):  # one command each
        done = param_set("head", head)
        assert done.returncode == 0, done.stdout + done.stderr
        serves(head)
    refused = param_set("head", "amplitude")  # none in heads_dir: refused, both places named
    assert refused.returncode == 1, refused.stdout
    assert f"{runs}/cartpole_seed0_amplitude.pt (or {runs}/amplitude/best.pt)" in refused.stdout, refused.stdout
    serves("angle")

    assert param_set("head", "d8").returncode == 0
    assert param_set("head_checkpoint", str(runs / "d8/best.pt")).returncode == 0  # pinned: one file for any head
    serves("d8")
    pinned = param_set("head", "angle")
    assert pinned.returncode == 1 and "holds a 'd8' head, not 'angle'" in pinned.stdout, pinned.stdout
    assert "clear it (`ros2 param set /head_node head_checkpoint ''`)" in pinned.stdout, pinned.stdout
    serves("d8")
    assert param_set("head_checkpoint", "").returncode == 0  # heads_dir's d8 again
    assert param_set("head", "angle").returncode == 0
    serves("angle")
    assert param_set("heads_dir", "").returncode == 0  # the shipped heads: the same files, one command each
    done = param_set("head", "d16")
    assert done.returncode == 0, done.stdout
    serves("d16")
    assert client.state("/head_node") == "active" and node.poll() is None
    assert "Traceback" not in procs.log(node)
