"""``recorder``: runs a teacher against ``env_node`` and records every step into a KD bag.

``ros2 run vkd_train recorder --ros-args -p teacher:=PATH -p out:=bags/NAME -p episodes:=N``
(``vkd record`` also passes ``provenance_b64``: the bag's provenance, JSON in base64).

For each observation it computes phi = f_T(o), the teacher logits z^T and a^T = argmax z^T,
answers with the action (``vkd/action``, stamped like the observation), and when env_node's
``vkd/transition`` for that stamp arrives, writes the complete step (observation, features,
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
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Image, JointState, Joy

from vkd_env.topics import (ACTION_QOS, ACTION_TOPIC, EPISODE_SUB_QOS, EPISODE_TOPIC, OBS_SUB_QOS, OBS_TOPIC,
                              TRANSITION_TOPIC, image_to_observation, stamp_to_ns)
from vkd_env.errors import VkdError
from vkd_env.spin import declare_checked, publish_status, run_node, spin_until, try_publish
from vkd_train.bags import schema as bf


MALFORMED_KINDS = ("encoding", "size", "data_length")
# (name, default, description, limits)
PARAMETERS = (
    ("teacher", "", "teacher checkpoint that acts and labels every step (required)", {}),
    ("out", "", "bag directory to create (required; never overwritten)", {}),
    ("episodes", 0, "episode results to record, then stop (0: see min_steps, or until stopped)", dict(low=0, high=10**9)),
    ("provenance_b64", "", "the bag's provenance: JSON, base64-encoded (vkd record passes it)", {}),
    ("block_steps", 64, "steps per written block (a killed recorder loses at most one block)", dict(low=1, high=100_000)),
    ("min_steps", 0, "stop at the first episode end once this many steps are recorded (0: off)", dict(low=0, high=10**12)),
    ("max_pending", 1000, "observations answered but not yet completed by a transition that are kept; beyond it "
                          "the oldest is dropped and counted", dict(low=1, high=1_000_000)),
)


def _with_frames(writer_class):
    """``writer_class`` (``KDBagWriter``) that also writes each step's newest frame (``/vkd/frame``, a
    mono8 Image) under the step's stamp, right after its observation, so it lands in the block's image
    chunks: feature-level readers never decompress it, and a cut-back block loses both together."""

    class FrameWriter(writer_class):
        def __init__(self, *args, **kwargs) -> None:
            self.frames: dict[int, bytes] = {}
            super().__init__(*args, **kwargs)

        def add_step(self, stamp: int, obs: bytes, features: bytes, action: bytes, transition: bytes,
                     frame: bytes | None = None) -> None:
            if frame is not None:
                self.frames[stamp] = frame
            super().add_step(stamp, obs, features, action, transition)

        def _write(self, topic: str, stamp: int, data: bytes) -> None:
            super()._write(topic, stamp, data)
            if topic == bf.OBS and stamp in self.frames:
                super()._write(bf.FRAME, stamp, self.frames.pop(stamp))

    return FrameWriter


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("recorder")
        p = {name: declare_checked(self, name, default, description, read_only=True, **limits)
             for name, default, description, limits in PARAMETERS}
        from vkd_env.spin import check_parameter_names

        check_parameter_names(self)  # a name no recorder has (-p or a params file): refused before the bag is made
        import base64
        import binascii
        import json

        import torch

        torch.set_num_threads(1)
        from vkd_env.envs import frame_tag, spec
        from vkd_policy import load_policy
        from vkd_train.bags.writer import KDBagWriter

        teacher, out = p["teacher"], p["out"]
        if not teacher or not out:
            raise VkdError("recorder needs -p teacher:=PATH and -p out:=BAG_DIR")
        self.policy = load_policy(teacher, expect_head="teacher")
        self.env_id = str(self.policy.metadata["env_id"])
        try:
            spec(self.env_id)
        except VkdError as error:
            raise VkdError(f"{teacher} is a teacher for {self.env_id}, which no env_node here serves: {error.problem}",
                           error.fix) from None
        # env_node stamps its frames vkd/<tag>/<episode>/<t> and its episode results hardware_id=<env id>
        self.frame_prefix = f"vkd/{frame_tag(self.env_id)}/"
        self.episodes, self.min_steps, self.max_pending = p["episodes"], p["min_steps"], p["max_pending"]
        encoded = p["provenance_b64"]
        try:
            provenance = json.loads(base64.b64decode(encoded, validate=True)) if encoded else {"teacher": teacher}
        except (binascii.Error, ValueError) as error:
            raise VkdError(f"parameter provenance_b64 is not base64-encoded JSON ({error})",
                           "leave it empty, or pass what vkd record passes") from None
        if not isinstance(provenance, dict):
            raise VkdError("parameter provenance_b64 must encode a JSON object", "leave it empty")
        self.writer = _with_frames(KDBagWriter)(out, provenance, block_steps=p["block_steps"])
        self.pending: dict[int, tuple] = {}
        self.answered: dict[int, None] = {}  # recent stamps we answered (bounded): an episode result must end on one
        self.counts = {"answered": 0, "episodes": 0, "malformed": 0, "foreign": 0, "pending_dropped": 0,
                       "publish_failed": 0, "unmatched_transitions": 0}
        self.kinds: dict[str, int] = {}
        self.done_episodes = 0
        self.failed: str | None = None
        self.finished = False
        self.stop_after: int | None = None  # stamp of the last step to record
        self.action_pub = self.create_publisher(Joy, ACTION_TOPIC, ACTION_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(Image, OBS_TOPIC, self._on_observation, OBS_SUB_QOS)
        self.create_subscription(JointState, TRANSITION_TOPIC, self._on_transition, EPISODE_SUB_QOS)
        self.create_subscription(DiagnosticArray, EPISODE_TOPIC, self._on_episode, EPISODE_SUB_QOS)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(f"recording {teacher} into {out} ({self.episodes or 'until stopped'} episodes)")

    def _skip(self, group: str, kind: str, detail: str) -> None:
        """Count a skipped message by kind (``malformed`` or ``foreign``); log once per kind."""
        self.counts[group] += 1
        key = f"{group}_{kind}"
        self.kinds[key] = self.kinds.get(key, 0) + 1
        if self.kinds[key] == 1:
            self.get_logger().warning(f"skipped a {group} message ({kind}): {detail} (logged once per kind)")

    def _on_observation(self, msg: Image) -> None:
        if self.finished or self.stop_after is not None:
            return
        if not msg.header.frame_id.startswith(self.frame_prefix):
            self._skip("foreign", "observation", f"frame id {msg.header.frame_id!r} is not {self.frame_prefix}...: "
                                                 "not from the env_node of this recording")
            return
        stamp = stamp_to_ns(msg.header.stamp)
        try:
            obs = image_to_observation(msg)
        except ValueError as error:
            text = str(error)
            kind = text.split(" ", 1)[0]
            self._skip("malformed", {"data": "data_length"}.get(kind, kind) if kind in ("encoding", "size", "data")
                       else "observation", text)
            return
        phi = self.policy.features(obs)
        logits = self.policy.head(phi)[0].detach().numpy().astype(np.float32)
        action = int(np.argmax(logits))
        self.pending.pop(stamp, None)  # a re-sent observation moves to the back
        frame = bf.encode_frame(stamp, obs[-1], msg.header.frame_id)  # /vkd/frame: the newest frame, mono8
        self.pending[stamp] = (serialize_message(msg), phi[0].numpy(), logits, action, frame)
        while len(self.pending) > self.max_pending:  # bounded: resets and lost transitions leave entries behind
            dropped = next(iter(self.pending))
            del self.pending[dropped]
            self.counts["pending_dropped"] += 1
            if self.counts["pending_dropped"] == 1:
                self.get_logger().warning(f"more than {self.max_pending} observations await their transition; dropping "
                                          "the oldest (counted as pending_dropped; logged once)")
        self.answered.pop(stamp, None)
        self.answered[stamp] = None
        while len(self.answered) > max(4 * self.max_pending, 4096):
            del self.answered[next(iter(self.answered))]
        reply = Joy()
        reply.header.stamp = msg.header.stamp
        reply.header.frame_id = "teacher"
        reply.axes = [float(v) for v in logits]
        reply.buttons = [action]
        if try_publish(self, self.action_pub, reply, self.counts):
            self.counts["answered"] += 1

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
        if len(msg.position) != 5 or not np.all(np.isfinite(msg.position)):
            self._skip("malformed", "transition", f"transition {stamp} has position {list(msg.position)[:8]}, "
                                                  "expected 5 finite values (reward, terminated, truncated, episode, t)")
            return
        part = self.pending.pop(stamp, None)
        if part is None:
            self.counts["unmatched_transitions"] += 1
            if self.counts["unmatched_transitions"] == 1:
                self.get_logger().warning(f"transition {stamp} answers no observation of ours; skipped (logged once)")
            return
        obs_cdr, phi, logits, action, frame = part
        self._guard(lambda: self.writer.add_step(stamp, obs_cdr, bf.encode_features(phi),
                                                 bf.encode_action(stamp, logits, action),
                                                 bf.encode_transition(stamp, list(msg.position)), frame=frame))
        self._check_done()

    def _check_done(self) -> None:
        """Done once the stopping episode's last step is written (topics may arrive in any order)."""
        if self.stop_after is not None and self.stop_after not in self.pending:
            self.finished = True

    def _on_episode(self, msg: DiagnosticArray) -> None:
        if self.finished:
            return
        if len(msg.status) != 1:
            self._skip("malformed", "episode", f"an episode result with {len(msg.status)} statuses, expected 1")
            return
        status, stamp = msg.status[0], stamp_to_ns(msg.header.stamp)
        if status.hardware_id != self.env_id or not status.name.startswith("vkd/episode/"):
            self._skip("foreign", "episode", f"episode result {status.name!r} from {status.hardware_id!r}: "
                                             f"not this recording's env_node ({self.env_id})")
            return
        if stamp not in self.answered:
            self._skip("foreign", "episode", f"episode result {status.name!r} ends on stamp {stamp}, "
                                             "an observation this recorder never answered")
            return
        values = {kv.key: kv.value for kv in status.values}
        if values.get("aborted") == "true":
            self.pending.pop(stamp, None)  # an abandoned step never gets its transition
        self._guard(lambda: self.writer.add_episode(stamp_to_ns(msg.header.stamp), serialize_message(msg)))
        self.done_episodes += 1
        self.counts["episodes"] = self.done_episodes
        self.get_logger().info(f"episode {values.get('episode')}: return {values.get('return')}, "
                               f"{values.get('length')} steps ({self.writer.steps} recorded)")
        if (self.episodes and self.done_episodes >= self.episodes) or (self.min_steps and self.writer.steps >= self.min_steps):
            self.stop_after = stamp_to_ns(msg.header.stamp)
            self._check_done()

    def _publish_diagnostics(self) -> None:
        from diagnostic_msgs.msg import DiagnosticStatus

        values = {"steps": str(self.writer.steps), "pending": str(len(self.pending)),
                  **{k: str(v) for k, v in self.counts.items()}, **{k: str(v) for k, v in self.kinds.items()}}
        skipped = self.counts["malformed"] + self.counts["foreign"] + self.counts["publish_failed"]
        level = DiagnosticStatus.ERROR if self.failed else DiagnosticStatus.WARN if skipped else DiagnosticStatus.OK
        publish_status(self, self.diag_pub, "vkd/recorder", level,
                       self.failed or (f"{skipped} messages skipped" if skipped else "recording"), values)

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
    # a signal never lands inside a bag write; close() finishes the bag and gives the exit code
    return run_node("recorder", RecorderNode, args, serve=lambda node, stop: spin_until(node, lambda: node.finished or stop.is_set()),
                    finish=lambda node, _stop: node.close())


if __name__ == "__main__":
    sys.exit(main())
