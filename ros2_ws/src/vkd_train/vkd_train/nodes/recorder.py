"""``recorder``: runs a teacher against ``env_node`` and records every step into a KD bag.

``ros2 run vkd_train recorder --ros-args -p teacher:=PATH -p out:=bags/NAME -p episodes:=N``
(``vkd record`` also passes ``provenance_b64``: the bag's provenance, JSON in base64).

For each observation it computes phi = f_T(o), the teacher logits z^T and a^T = argmax z^T,
answers with the action (``/vkd/action``, stamped like the observation), and when env_node's
``/vkd/transition`` for that stamp arrives, writes the complete step (observation, features,
logits + action, transition) under the step's stamp. Episode results are recorded too. It exits
after ``episodes`` results, or at the first episode end once ``min_steps`` steps are recorded
(0 = until stopped).

Nothing lost: on SIGINT/SIGTERM (any number of them) the recorder finishes the callback it is in
and closes the bag properly with every completed step; a write error (disk full, permission) stops
the recording with a clear message and the bag is cut back to its last complete block and closed in
place; after SIGKILL, ``vkd bag repair PATH`` does the same.
"""
from __future__ import annotations

import sys

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Image, JointState, Joy

from vkd_env.topics import (ACTION_QOS, ACTION_TOPIC, EPISODE_SUB_QOS, EPISODE_TOPIC, OBS_SUB_QOS, OBS_TOPIC,
                              TRANSITION_TOPIC, image_to_observation, stamp_to_ns)
from vkd_env.errors import VkdError
from vkd_env.spin import ignore_stop_signals, init_with_stop_flag, spin_until
from vkd_train.bags import schema as bf


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("recorder")
        ro = ParameterDescriptor(read_only=True)
        for name, default in (("teacher", ""), ("out", ""), ("episodes", 0), ("provenance_b64", ""), ("block_steps", 64),
                              ("min_steps", 0)):
            self.declare_parameter(name, default, ro)
        import json

        import torch

        torch.set_num_threads(1)
        from vkd_policy import load_policy
        from vkd_train.bags.writer import KDBagWriter

        teacher = self.get_parameter("teacher").value
        out = self.get_parameter("out").value
        if not teacher or not out:
            raise VkdError("recorder needs -p teacher:=PATH and -p out:=BAG_DIR")
        self.policy = load_policy(teacher, expect_head="teacher")
        self.episodes = int(self.get_parameter("episodes").value)
        self.min_steps = int(self.get_parameter("min_steps").value)
        import base64

        encoded = self.get_parameter("provenance_b64").value
        provenance = json.loads(base64.b64decode(encoded)) if encoded else {"teacher": teacher}
        self.writer = KDBagWriter(out, provenance, block_steps=int(self.get_parameter("block_steps").value))
        self.pending: dict[int, tuple] = {}
        self.done_episodes = 0
        self.failed: str | None = None
        self.finished = False
        self.stop_after: int | None = None  # stamp of the last step to record
        self.action_pub = self.create_publisher(Joy, ACTION_TOPIC, ACTION_QOS)
        self.create_subscription(Image, OBS_TOPIC, self._on_observation, OBS_SUB_QOS)
        self.create_subscription(JointState, TRANSITION_TOPIC, self._on_transition, EPISODE_SUB_QOS)
        self.create_subscription(DiagnosticArray, EPISODE_TOPIC, self._on_episode, EPISODE_SUB_QOS)
        self.get_logger().info(f"recording {teacher} into {out} ({self.episodes or 'until stopped'} episodes)")

    def _on_observation(self, msg: Image) -> None:
        if self.finished or self.stop_after is not None:
            return
        stamp = stamp_to_ns(msg.header.stamp)
        obs = image_to_observation(msg)
        phi = self.policy.features(obs)
        logits = self.policy.head(phi)[0].detach().numpy().astype(np.float32)
        action = int(np.argmax(logits))
        self.pending[stamp] = (serialize_message(msg), phi[0].numpy(), logits, action)
        reply = Joy()
        reply.header.stamp = msg.header.stamp
        reply.header.frame_id = "teacher"
        reply.axes = [float(v) for v in logits]
        reply.buttons = [action]
        self.action_pub.publish(reply)

    def _guard(self, write) -> None:
        try:
            write()
        except OSError as error:
            self.failed = f"write error on {self.writer.path}: {error.strerror or error}"
            self.get_logger().error(self.failed + "; stopping the recording and closing the bag at its last complete block")
            self.finished = True

    def _on_transition(self, msg: JointState) -> None:
        if self.finished:
            return
        stamp = stamp_to_ns(msg.header.stamp)
        part = self.pending.pop(stamp, None)
        if part is None:
            self.get_logger().warning(f"transition {stamp} answers no observation of ours; skipped")
            return
        obs_cdr, phi, logits, action = part
        self._guard(lambda: self.writer.add_step(stamp, obs_cdr, bf.encode_features(phi),
                                                 bf.encode_action(stamp, logits, action),
                                                 bf.encode_transition(stamp, list(msg.position))))
        self._check_done()

    def _check_done(self) -> None:
        """Done once the stopping episode's last step is written (topics may arrive in any order)."""
        if self.stop_after is not None and self.stop_after not in self.pending:
            self.finished = True

    def _on_episode(self, msg: DiagnosticArray) -> None:
        if self.finished:
            return
        self._guard(lambda: self.writer.add_episode(stamp_to_ns(msg.header.stamp), serialize_message(msg)))
        self.done_episodes += 1
        values = {kv.key: kv.value for kv in msg.status[0].values}
        self.get_logger().info(f"episode {values.get('episode')}: return {values.get('return')}, "
                               f"{values.get('length')} steps ({self.writer.steps} recorded)")
        if (self.episodes and self.done_episodes >= self.episodes) or (self.min_steps and self.writer.steps >= self.min_steps):
            self.stop_after = stamp_to_ns(msg.header.stamp)
            self._check_done()

    def close(self) -> int:
        """Close the bag: properly if all went well, cut back to the last block after a write error."""
        if self.failed:
            try:
                self.writer.abandon()
                print(f"recorder: {self.failed}. The bag holds the {self.writer.steps_flushed} steps written before it "
                      "and is readable.", file=sys.stderr)
            except OSError as error:
                print(f"recorder: {self.failed}; closing the bag failed too ({error}). Free space, then run "
                      f"`vkd bag repair {self.writer.path}`.", file=sys.stderr)
            return 1
        try:
            self.writer.close()
        except OSError as error:
            print(f"recorder: closing {self.writer.path} failed ({error}); run `vkd bag repair {self.writer.path}`",
                  file=sys.stderr)
            return 1
        self.get_logger().info(f"closed {self.writer.path}: {self.writer.steps} steps, {self.done_episodes} episodes")
        return 0


def main(args: list[str] | None = None) -> int:
    import signal

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a file-size limit surfaces as an OSError, not a kill
    stop = init_with_stop_flag(args)  # a signal never lands inside a bag write
    try:
        node = RecorderNode()
    except VkdError as error:
        print(f"recorder: error: {error}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    code = 0
    try:
        spin_until(node, lambda: node.finished or stop.is_set())
    finally:
        code = node.close()
        node.destroy_node()
        rclpy.try_shutdown()
        ignore_stop_signals()
    return code


if __name__ == "__main__":
    sys.exit(main())
