"""Evaluation over ROS 2: ``env_node`` + ``head_node`` as real processes in lockstep.

:func:`evaluate_over_ros` starts both with ``ros2 run`` on a private DDS domain, collects the
episode results the env publishes on ``vkd/episode``, and stops both. With the same policy, env
and seeds it gives the same episode returns as :func:`vkd_train.learn.evaluation.evaluate` in-process
(tested): episode k is seeded ``seed + k`` in both.
"""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from vkd_env.dds import use_vkd_profile
from vkd_env.errors import VkdError
from vkd_train.launch.processes import check_namespace, namespace_args, private_domain, ros2_command, signal_group


class LoopStopped(Exception):
    """The loop's ``stop()`` became true while it waited (a Ctrl-C during start-up); its processes are ended.
    Raised by the constructor, it carries ``log_dir``: the nodes' logs, kept (a stuck start-up is what they
    explain)."""

    log_dir = None


class RosLoop:
    """env_node + head_node processes and an rclpy listener for episode results and diagnostics."""

    def __init__(self, env: str, head: str, teacher: str | Path, head_checkpoint: str | Path | None = None,
                 seed: int = 0, episodes: int = 0, domain: int | None = None, backend: str = "fused",
                 attach=None, env_params: dict | None = None, head_params: dict | None = None,
                 namespace: str = "/", stop=None):
        """``attach(node)``, if given, is called with the listener node before any process starts (to add
        subscriptions of one's own, e.g. a per-step trace); its result is kept as ``self.attached``. With
        a listener attached, the loop restarts the episode (``vkd/reset``) once the listener has matched
        the head as well, so every step from ``self.first_episode`` on is seen whole (a DDS volatile
        writer does not resend to a reader that matched late, and an episode can end before discovery does).
        ``env_params`` are more ``env_node`` parameters (e.g. ``{"resend_s": 30.0}``), ``head_params`` more
        ``head_node`` ones (e.g. ``{"input": "frames"}``). ``namespace``: both nodes and the listener run in
        it (``-r __ns:=``), so loops in different namespaces share a domain without crossing over.
        ``stop()``, if given, is asked between spins of every wait (start-up's discovery included, up to a
        minute each): once true, the wait raises :class:`LoopStopped` (the constructor ends its processes first)."""
        self._stop = stop if stop is not None else (lambda: False)
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.node import Node

        from vkd_env.topics import EPISODE_SUB_QOS, EPISODE_TOPIC

        self.namespace = check_namespace(namespace)
        self.domain = domain if domain is not None else private_domain()
        # Each node's output goes to a file, never to an unread pipe (a full pipe would block the node).
        self.log_dir = Path(tempfile.mkdtemp(prefix="vkd-ros-loop-"))
        self.keep_logs = False
        self.env = dict(os.environ, ROS_DOMAIN_ID=str(self.domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
        head_args = ["-p", f"head:={head}", "-p", f"env:={env}", "-p", f"teacher_checkpoint:={teacher}",
                     "-p", f"backend:={backend}"]
        if head_checkpoint:
            head_args += ["-p", f"head_checkpoint:={head_checkpoint}"]
        head_args += [a for k, v in (head_params or {}).items() for a in ("-p", f"{k}:={v}")]
        ns = namespace_args(self.namespace)
        self.head_cmd = [ros2_command(), "run", "vkd_policy", "head_node", "--ros-args", *ns, *head_args]
        self.env_cmd = [ros2_command(), "run", "vkd_env", "env_node", "--ros-args", *ns, "-p", f"env:={env}",
                        "-p", f"seed:={seed}", "-p", f"episodes:={episodes}",
                        *[a for k, v in (env_params or {}).items() for a in ("-p", f"{k}:={v}")]]
        use_vkd_profile()  # the listener gets full-size frames through shared memory too
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.domain)
        self.node = Node("vkd_ros_eval", namespace=self.namespace, context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.episodes: list[dict] = []
        self.diagnostics: dict[str, dict] = {}
        episode_sub = self.node.create_subscription(DiagnosticArray, EPISODE_TOPIC, self._on_episode, EPISODE_SUB_QOS)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.attached = attach(self.node) if attach is not None else None
        # Order matters: a lockstep env_node cannot step before a policy answers, so the policy starts
        # only once this listener has matched the env's episode writer. Discovery can take seconds, and
        # an env that finished before the listener found it would take its results with it.
        self.head: subprocess.Popen | None = None
        self.env_proc = self.start_env()
        try:
            self.spin_until(lambda: episode_sub.get_publisher_count() >= 1, 60, "the env_node to be discovered")
            # every listener on a topic the env publishes has matched it too, so none misses the first step
            from_env = [s for s in self.node.subscriptions if not s.topic_name.endswith(("/action", "/diagnostics"))]
            self.spin_until(lambda: all(s.get_publisher_count() >= 1 for s in from_env), 60,
                            "the listeners to match the env_node")
        except BaseException as error:
            self._close_after(error)
            raise
        self.head = self.start_head()
        self.first_episode = 0
        if attach is not None:
            to_head = [s for s in self.node.subscriptions if s.topic_name.endswith("/action")]
            heard = _count_messages(to_head)
            try:
                # matched here (the reader side) is not enough: the head's writer matches this reader on its
                # own time, and sends nothing to it before. An answer that arrived proves both directions.
                self.spin_until(lambda: all(s.get_publisher_count() >= 1 for s in to_head) and all(heard.values()), 60,
                                "the listeners to match the head_node and hear an answer")
                self.first_episode = self.restart_episode()
            except BaseException as error:
                self._close_after(error)
                raise

    def restart_episode(self, timeout: float = 30.0) -> int:
        """Abandon the env's episode in progress (``vkd/reset``); the number of the episode it started."""
        from std_srvs.srv import Trigger

        from vkd_env.topics import RESET_SERVICE

        client = self.node.create_client(Trigger, RESET_SERVICE)
        try:
            self.spin_until(lambda: client.service_is_ready(), timeout, "the env's reset service")
            future = client.call_async(Trigger.Request())
            self.spin_until(future.done, timeout, "the env to restart its episode")
            reply = future.result()
        finally:
            self.node.destroy_client(client)
        started = re.match(r"episode (\d+) started", reply.message) if reply.success else None
        if started is None:
            raise VkdError(f"env_node refused to restart its episode: {reply.message}\n{self.state()}")
        return int(started.group(1))

    def _start(self, name: str, cmd: list[str]) -> subprocess.Popen:
        with open(self.log_dir / f"{name}.log", "a") as log:
            return subprocess.Popen(cmd, env=self.env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                    start_new_session=True)

    def start_head(self) -> subprocess.Popen:
        return self._start("head_node", self.head_cmd)

    def start_env(self) -> subprocess.Popen:
        return self._start("env_node", self.env_cmd)

    def log_tail(self, name: str, chars: int = 1500) -> str:
        try:
            return (self.log_dir / f"{name}.log").read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    def state(self) -> str:
        """What the loop looks like now, for error messages: processes, results seen, node logs."""
        def status(p: subprocess.Popen | None) -> str:
            return "not started" if p is None else "running" if p.poll() is None else f"exited {p.returncode}"

        lines = [f"domain {self.domain}; episodes received {len(self.episodes)}; "
                 f"env_node {status(self.env_proc)}; head_node {status(self.head)}"]
        for name in ("vkd/env_node", "vkd/head_node"):
            if name in self.diagnostics:
                d = self.diagnostics[name]
                lines.append(f"{name} diagnostics: " + ", ".join(f"{k}={v}" for k, v in d.items() if k != "_message"))
        for name in ("env_node", "head_node"):
            lines.append(f"--- {name} log ({self.log_dir / (name + '.log')}):\n{self.log_tail(name)}")
        self.keep_logs = True  # an error names these files: they stay
        return "\n".join(lines)

    @staticmethod
    def kill(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
        """Signal a node's whole process group (``ros2 run`` and the node it started)."""
        signal_group(proc, sig)

    def _on_episode(self, msg) -> None:
        for s in msg.status:
            self.episodes.append({kv.key: kv.value for kv in s.values} | {"_received": time.monotonic()})

    def _on_diag(self, msg) -> None:
        """Keep this loop's statuses, by their root-namespace names (``vkd/head_node``) whatever the namespace."""
        from vkd_env.spin import status_name

        prefix = status_name(self.namespace, "")  # what a node in this namespace puts before its status names
        for s in msg.status:
            if s.name.startswith(prefix):
                self.diagnostics[s.name[len(prefix):]] = {kv.key: kv.value for kv in s.values} | {"_message": s.message}

    def spin_until(self, predicate, timeout: float, what: str) -> None:
        """Spin the listener until ``predicate()``; a node that fails, or an env_node that finished without
        ``predicate()`` becoming true within a few seconds, ends the wait early with the loop's state."""
        end = time.monotonic() + timeout
        env_gone = None
        while time.monotonic() < end:
            if predicate():
                return
            if self._stop() and not predicate():  # (a stop the predicate itself answers is its own end)
                raise LoopStopped(f"stopped while waiting for {what}")
            self.executor.spin_once(timeout_sec=0.05)
            for name, p in (("env_node", self.env_proc), ("head_node", self.head)):
                if p is not None and p.poll() not in (None, 0):
                    raise VkdError(f"{name} exited with code {p.returncode} while waiting for {what}\n{self.state()}")
            if self.env_proc.poll() == 0:
                env_gone = env_gone or time.monotonic()
                if time.monotonic() - env_gone > 5.0:
                    raise VkdError(f"env_node finished, but {what} never arrived\n{self.state()}")
        raise VkdError(f"timed out after {timeout:.0f} s waiting for {what}\n{self.state()}")

    def _close_after(self, error: BaseException) -> None:
        if isinstance(error, LoopStopped):
            self.keep_logs = True
            error.log_dir = self.log_dir
        self.close()

    def close(self) -> None:
        procs = [p for p in (self.env_proc, self.head) if p is not None]
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                pass
            # then the whole process group, always: `ros2 run` may have exited while the node it started
            # still lingers, and a node left over on this domain would talk to the next loop started here
            self.kill(p)
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        self.executor.shutdown()
        self.node.destroy_node()
        import rclpy

        rclpy.shutdown(context=self.context)
        if not self.keep_logs:
            shutil.rmtree(self.log_dir, ignore_errors=True)


def evaluate_over_ros(env: str, head: str, teacher, head_checkpoint=None, episodes: int = 5, seed: int = 0,
                      timeout: float = 600.0, progress: bool = False, backend: str = "fused") -> dict:
    loop = RosLoop(env, head, teacher, head_checkpoint, seed=seed, episodes=episodes, backend=backend)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc=f"over ROS: {head}", unit="ep", leave=False)
    try:
        start = time.monotonic()
        seen = 0

        def done():
            nonlocal seen
            if bar is not None and len(loop.episodes) > seen:
                bar.update(len(loop.episodes) - seen)
                seen = len(loop.episodes)
            return len(loop.episodes) >= episodes

        loop.spin_until(done, timeout, f"{episodes} episodes")
        wall = time.monotonic() - start
    finally:
        if bar is not None:
            bar.close()
        loop.close()
    ordered = sorted(loop.episodes, key=lambda e: int(e["episode"]))
    returns = [float(e["return"]) for e in ordered]
    steps = sum(int(e["length"]) for e in ordered)
    # the loop's own speed: the episodes after the first, between the first's end and the last's (the
    # first also holds both nodes' start-up and discovery); with one episode, all of it
    if len(ordered) >= 2 and ordered[-1]["_received"] > ordered[0]["_received"]:
        rate = sum(int(e["length"]) for e in ordered[1:]) / (ordered[-1]["_received"] - ordered[0]["_received"])
    else:
        rate = steps / wall
    return {"returns": returns, "mean": sum(returns) / len(returns), "steps": steps, "wall_s": wall,
            "steps_per_s": rate}


def _count_messages(subscriptions) -> dict[int, int]:
    """Count what each subscription receives from now on (its callback wrapped): {id(sub): count}."""
    counts = {id(s): 0 for s in subscriptions}
    for sub in subscriptions:
        inner = sub.callback

        def counted(*args, _inner=inner, _key=id(sub)):
            counts[_key] += 1
            return _inner(*args)

        sub.callback = counted
    return counts
