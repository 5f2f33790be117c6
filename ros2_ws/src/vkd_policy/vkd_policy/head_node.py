"""``head_node``: deploys a composed student (frozen encoder + head) over ROS 2.

Until the checkpoints it needs exist, the node starts *unconfigured*: it logs which
checkpoint is missing and how to make it, reports the same on ``/diagnostics``,
publishes no action, and keeps its parameters queryable. It never dies on that.
"""
from __future__ import annotations

import sys

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from vkd_policy import paths

HEADS = ("teacher", "d512", "d16", "d8", "angle", "amplitude")
BACKENDS = ("fused", "default.qubit", "lightning.qubit")
DEVICES = ("cpu", "cuda")


class HeadNode(Node):
    """Subscribes to observations, publishes one stamped action (and logits) for each."""

    def __init__(self) -> None:
        super().__init__("head_node")
        self._declare("head", "angle", f"which head serves actions: {'|'.join(HEADS)}")
        self._declare("env", "cartpole", "environment the checkpoints belong to: cartpole|acrobot")
        self._declare("teacher_checkpoint", "", "teacher checkpoint (frozen encoder); empty: the shipped one")
        self._declare("head_checkpoint", "", "distilled head checkpoint; empty: the shipped one for `head`")
        self._declare("backend", "fused", f"VQC simulator: {'|'.join(BACKENDS)}")
        self._declare("device", "cpu", f"torch device: {'|'.join(DEVICES)}")
        self.add_on_set_parameters_callback(self._validate)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._problem = ""
        self._configure()
        self.create_timer(1.0, self._publish_diagnostics)

    def _declare(self, name: str, default: str, description: str) -> None:
        self.declare_parameter(name, default, ParameterDescriptor(description=description))

    def _validate(self, params) -> SetParametersResult:
        for p in params:
            allowed = {"head": HEADS, "backend": BACKENDS, "device": DEVICES, "env": paths.ENV_NAMES}.get(p.name)
            if allowed is not None and p.value not in allowed:
                return SetParametersResult(
                    successful=False, reason=f"{p.name}={p.value!r} is not one of {', '.join(allowed)}"
                )
        return SetParametersResult(successful=True)

    def _configure(self) -> None:
        env = self.get_parameter("env").value
        head = self.get_parameter("head").value
        teacher = self.get_parameter("teacher_checkpoint").value or str(paths.default_teacher_path(env))
        needed = [("teacher", teacher)]
        if head != "teacher":
            needed.append(("head", self.get_parameter("head_checkpoint").value
                           or str(paths.default_head_path(env, head))))
        from pathlib import Path

        missing = [f"{kind} checkpoint {path}" for kind, path in needed if not Path(path).is_file()]
        if missing:
            self._problem = (
                f"unconfigured: missing {' and '.join(missing)}. Make a teacher with "
                f"`vkd teacher --env {env} --seed 0 --route staged --out {teacher}` and a head with "
                f"`vkd distill ... --head {head}`, or set teacher_checkpoint/head_checkpoint."
            )
            self.get_logger().error(self._problem)
            return
        self._problem = "unconfigured: policy loading arrives with the vkd_policy heads"
        self.get_logger().error(self._problem)

    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus(
            level=DiagnosticStatus.ERROR if self._problem else DiagnosticStatus.OK,
            name="vkd/head_node",
            message=self._problem or "serving",
            hardware_id="vkd",
            values=[KeyValue(key="head", value=str(self.get_parameter("head").value))],
        )
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    node = HeadNode()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
