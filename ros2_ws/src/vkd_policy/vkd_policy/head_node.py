"""``head_node``: deploys a composed student (frozen encoder + head) over ROS 2.

``ros2 run vkd_policy head_node --ros-args -p head:=angle``

* subscribes ``/vkd/observation`` (``sensor_msgs/Image``, 8UC4 84x84, see env_node) and publishes
  for each valid one a ``sensor_msgs/Joy`` on ``/vkd/action``: ``header.stamp`` = the observation's
  stamp, ``header.frame_id`` = the head serving, ``axes`` = the logits, ``buttons`` = [argmax];
* parameters: ``head`` (teacher|d512|d16|d8|angle|amplitude), ``env`` (cartpole|acrobot),
  ``teacher_checkpoint`` and ``head_checkpoint`` (empty: the shipped ``models/teachers/<env>_seed0.pt``
  and ``models/heads/<env>_seed0_<head>.pt``), ``backend`` (fused|default.qubit|lightning.qubit),
  ``device`` (cpu|cuda), ``threads`` (torch CPU threads, default 1: the env runs beside it);
* changing ``head`` (or a checkpoint, backend, device) at runtime loads the new policy inside the
  parameter callback, which the single-threaded executor never runs in the middle of a frame: the
  swap happens between two frames, no action dropped or doubled. A value that is invalid or whose
  checkpoint does not load is refused with the reason and the old head keeps serving;
* a malformed observation (wrong encoding, size or data length) is counted, logged once per kind,
  and gets no action; the node never dies on input;
* ``/diagnostics`` (1 Hz): per-frame latency p50/p99 (receive -> publish), frames, actions,
  malformed counts, and what is missing while unconfigured.

Until its checkpoints exist the node starts *unconfigured*: it logs which checkpoint is missing and
how to make it, reports the same on ``/diagnostics``, publishes nothing, keeps its parameters
queryable, and never crashes.
"""
from __future__ import annotations

import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from sensor_msgs.msg import Image, Joy

from vkd_env.topics import ACTION_QOS, ACTION_TOPIC, OBS_SUB_QOS, OBS_TOPIC, image_to_observation
from vkd_env.envs import ENV_IDS
from vkd_env.errors import VkdError
from vkd_env.spin import declare_checked, one_line, param_problem, publish_status, spin_until, try_publish
from vkd_policy import paths

HEADS = ("teacher", "d512", "d16", "d8", "angle", "amplitude")
BACKENDS = ("fused", "default.qubit", "lightning.qubit")
DEVICES = ("cpu", "cuda")
CHOICES = {"head": HEADS, "backend": BACKENDS, "device": DEVICES, "env": paths.ENV_NAMES}
RELOAD = ("head", "env", "teacher_checkpoint", "head_checkpoint", "backend", "device")
# (name, default, description, limits, read_only)
PARAMETERS = (
    ("head", "angle", "which head serves actions", dict(choices=HEADS), False),
    ("env", "cartpole", "environment the checkpoints belong to", dict(choices=paths.ENV_NAMES), False),
    ("teacher_checkpoint", "", "teacher checkpoint (frozen encoder); empty: the shipped one", {}, False),
    ("head_checkpoint", "", "distilled head checkpoint; empty: the shipped one for `head`", {}, False),
    ("backend", "fused", "VQC simulator", dict(choices=BACKENDS), False),
    ("device", "cpu", "torch device", dict(choices=DEVICES), False),
    ("threads", 1, "torch CPU threads (the env runs beside it)", dict(low=1, high=256), True),
)
SPECS = {name: (default, limits) for name, default, _, limits, _ in PARAMETERS}


class Unconfigured(Exception):
    """A checkpoint the configuration needs is missing: the message says which and how to get it."""


def build_policy(cfg: dict):
    """Load the policy ``cfg`` asks for, or raise Unconfigured / VkdError naming the problem."""
    env, head = cfg["env"], cfg["head"]
    teacher = Path(cfg["teacher_checkpoint"] or paths.default_teacher_path(env))
    head_path = None if head == "teacher" else Path(cfg["head_checkpoint"] or paths.default_head_path(env, head))
    missing = [f"{kind} checkpoint {p}" for kind, p in (("teacher", teacher), ("head", head_path)) if p and not p.is_file()]
    if missing:
        raise Unconfigured(
            f"unconfigured: missing {' and '.join(missing)}. Make a teacher with "
            f"`vkd teacher --env {env} --seed 0 --route staged --out {teacher}` and a head with "
            f"`vkd distill --bag BAG --head {head} --out DIR` (then copy DIR/best.pt there), "
            "or set teacher_checkpoint/head_checkpoint.")
    if cfg["device"] == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise VkdError("device=cuda but no CUDA device is available", "use device:=cpu")
    from vkd_policy.policy import load_policy

    n_actions = 2 if env == "cartpole" else 3
    if head == "teacher":
        policy = load_policy(teacher, device=cfg["device"], expect_head="teacher", expect_actions=n_actions)
    else:
        policy = load_policy(head_path, teacher=teacher, backend=cfg["backend"], device=cfg["device"],
                             expect_head=head, expect_actions=n_actions)
    if policy.metadata["env_id"] != ENV_IDS[env]:
        raise VkdError(f"the checkpoint is for {policy.metadata['env_id']}, not {ENV_IDS[env]}", f"set env or use a {env} checkpoint")
    return policy


class HeadNode(Node):
    """Subscribes to observations, publishes one stamped action (and logits) for each."""

    def __init__(self) -> None:
        super().__init__("head_node")
        for name, default, description, limits, read_only in PARAMETERS:  # a bad value: VkdError naming it
            declare_checked(self, name, default, description, read_only=read_only, **limits)
        import torch

        torch.set_num_threads(max(1, int(self.get_parameter("threads").value)))
        self.policy = None
        self.problem = ""
        self.counts = {"frames": 0, "actions": 0, "malformed": 0, "swaps": 0, "nonfinite_logits": 0, "publish_failed": 0}
        self.malformed_kinds: dict[str, int] = {}
        self.latency_ms: deque[float] = deque(maxlen=1000)
        self._action_pub = self.create_publisher(Joy, ACTION_TOPIC, ACTION_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(Image, OBS_TOPIC, self._on_observation, OBS_SUB_QOS)
        self._configure(self._config())
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.create_timer(1.0, self._publish_diagnostics)

    def _config(self, **override) -> dict:
        cfg = {name: self.get_parameter(name).value for name in RELOAD}
        cfg.update(override)
        return cfg

    def _configure(self, cfg: dict) -> None:
        try:
            self.policy = build_policy(cfg)
            self.problem = ""
            self.get_logger().info(f"serving head {cfg['head']} ({cfg['env']}, backend {cfg['backend']}, {cfg['device']})")
        except Exception as error:  # noqa: BLE001 - any checkpoint failure leaves the node unconfigured, never dead
            self.policy, self.problem = None, _reason(error)
            self.get_logger().error(f"unconfigured: {self.problem}" if not self.problem.startswith("unconfigured")
                                    else self.problem)

    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {}
        for p in params:
            if p.name in SPECS:
                default, limits = SPECS[p.name]
                problem = param_problem(p.name, p.value, default, **limits)
                if problem:
                    return SetParametersResult(successful=False, reason=problem)
            if p.name in RELOAD:
                changes[p.name] = p.value
        if not changes:
            return SetParametersResult(successful=True)
        cfg = self._config(**changes)
        try:
            policy = build_policy(cfg)  # loaded before anything changes: a failure leaves the old head serving
        except Exception as error:  # noqa: BLE001 - a checkpoint that does not load is a refused value
            reason = _reason(error)
            self.get_logger().warning(f"refused {changes}: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        self.policy, self.problem = policy, ""
        self.counts["swaps"] += 1
        self.get_logger().info(f"now serving head {cfg['head']} (backend {cfg['backend']}, {cfg['device']})")
        return SetParametersResult(successful=True)

    def _malformed(self, kind: str, detail: str) -> None:
        self.counts["malformed"] += 1
        self.malformed_kinds[kind] = self.malformed_kinds.get(kind, 0) + 1
        if self.malformed_kinds[kind] == 1:
            self.get_logger().warning(f"malformed observation ({kind}): {detail}; no action sent (logged once per kind)")

    def _on_observation(self, msg: Image) -> None:
        start = time.perf_counter()
        self.counts["frames"] += 1
        try:
            obs = image_to_observation(msg)
        except ValueError as error:
            text = str(error)
            kind = text.split(" ", 1)[0] if text.split(" ", 1)[0] in ("encoding", "size", "data") else "other"
            self._malformed(kind if kind != "data" else "data_length", text)
            return
        if self.policy is None:
            return
        logits = self.policy.logits(obs)[0]
        if not np.all(np.isfinite(logits)):
            self.counts["nonfinite_logits"] += 1
            if self.counts["nonfinite_logits"] == 1 or self.counts["nonfinite_logits"] % 1000 == 0:
                self.get_logger().error(f"head {self.policy.metadata['head']} gave non-finite logits {logits.tolist()} "
                                        f"({self.counts['nonfinite_logits']} so far); no action sent (its weights are "
                                        "NaN/inf or it overflowed: check the checkpoint)")
            return
        action = Joy()
        action.header.stamp = msg.header.stamp
        action.header.frame_id = str(self.policy.metadata["head"])
        action.axes = [float(v) for v in logits]
        action.buttons = [int(np.argmax(logits))]
        if not try_publish(self, self._action_pub, action, self.counts):
            return
        self.counts["actions"] += 1
        self.latency_ms.append(1000 * (time.perf_counter() - start))

    def _publish_diagnostics(self) -> None:
        values = {"head": str(self.get_parameter("head").value), "backend": str(self.get_parameter("backend").value),
                  **{k: str(v) for k, v in self.counts.items()},
                  **{f"malformed_{k}": str(v) for k, v in self.malformed_kinds.items()}}
        if self.latency_ms:
            lat = np.array(self.latency_ms)
            values.update(latency_p50_ms=f"{np.percentile(lat, 50):.3f}", latency_p99_ms=f"{np.percentile(lat, 99):.3f}")
        level, message = DiagnosticStatus.OK, "serving"
        if self.counts["nonfinite_logits"] or self.counts["publish_failed"]:
            level = DiagnosticStatus.WARN
            message = (f"serving; {self.counts['nonfinite_logits']} frames with non-finite logits and "
                       f"{self.counts['publish_failed']} failed publishes got no action")
        if self.problem:
            level, message = DiagnosticStatus.ERROR, self.problem
        publish_status(self, self._diag_pub, "vkd/head_node", level, message, values)


def _reason(error: Exception) -> str:
    """One line saying why a configuration was refused (a foreign exception names its type)."""
    if isinstance(error, (Unconfigured, VkdError)):
        return one_line(error)
    return f"the checkpoint does not load ({type(error).__name__}: {' '.join(str(error).split())[:300]})"


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    try:
        node = HeadNode()
    except VkdError as error:  # a bad parameter value: one line naming it, exit code 2
        print(f"head_node: error: {one_line(error)}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    try:
        spin_until(node)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
