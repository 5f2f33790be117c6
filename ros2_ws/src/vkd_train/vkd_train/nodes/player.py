"""``player``: replays a bag's recorded observations onto ``vkd/observation``.

``ros2 run vkd_train player --ros-args -p bag:=PATH [-p mode:=lockstep|rate] [-p rate_hz:=50.0]``

Each observation keeps its recorded stamp, so a policy's answer joins the recorded step by stamp.
``rate`` publishes at ``rate_hz`` and then waits ``answer_wait_s`` for late answers; ``lockstep``
(default) publishes the next observation only when the answer (``vkd/action``, same stamp) to the
previous one has arrived, so a student runs on the teacher's data at its own speed. At the end it
prints how many observations were answered and how often the answers agreed with the recorded
teacher actions (over the answered ones); in rate mode it warns about every observation that went
unanswered (the observation topic keeps only the latest, so a head slower than the rate misses
frames); when no head answered at all it says so instead of printing an agreement.

SIGINT and SIGTERM (any number of them) end it cleanly: it stops at the next callback boundary,
prints the summary of what was played so far and exits without a traceback. Exit code 0, or 1 if no
observation was answered, 2 for a bad parameter or an unreadable bag.
"""
from __future__ import annotations

import sys
import time

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import Image, Joy

from vkd_env.errors import VkdError
from vkd_env.spin import declare_checked, run_node, spin_until
from vkd_env.topics import ACTION_QOS, ACTION_TOPIC, OBS_QOS, OBS_TOPIC, observation_to_image, stamp_to_ns

MODES = ("lockstep", "rate")
# (name, default, description, limits)
PARAMETERS = (
    ("bag", "", "KD bag directory to replay (required)", {}),
    ("mode", "lockstep", "lockstep: next observation once the previous is answered; rate: at rate_hz", dict(choices=MODES)),
    ("rate_hz", 50.0, "observations per second in rate mode", dict(low=0.1, high=100_000.0)),
    ("answer_wait_s", 1.0, "rate mode: after the last observation, wait this long for late answers (s)",
     dict(low=0.0, high=3600.0)),
    ("patience_s", 5.0, "lockstep: warn when an observation has waited this long for its answer (s)",
     dict(low=0.1, high=3600.0)),
    ("wait_for_head_s", 10.0, "rate mode: before the first observation, wait up to this long for a head (a "
     "subscriber of the observations that publishes actions) to be discovered (s)", dict(low=0.0, high=3600.0)),
)


class PlayerNode(Node):
    def __init__(self) -> None:
        super().__init__("player")
        p = {name: declare_checked(self, name, default, description, read_only=True, **limits)
             for name, default, description, limits in PARAMETERS}
        from vkd_env.spin import check_parameter_names

        check_parameter_names(self)  # a name no player has (-p or a params file): refused by name
        from vkd_train.bags.dataset import read_bag, read_observations

        path = p["bag"]
        if not path:
            raise VkdError("player needs -p bag:=BAG_DIR", "pass a bag written by vkd record")
        self.stamps, self.frames = read_observations(path)
        if len(self.stamps) == 0:
            raise VkdError(f"{path} holds no observations", "pass a bag written by vkd record")
        arrays = read_bag(path)
        self.teacher_actions = dict(zip(arrays.stamps.tolist(), arrays.actions.tolist()))
        self.mode, self.rate_hz = p["mode"], p["rate_hz"]
        self.answer_wait_s, self.patience_s = p["answer_wait_s"], p["patience_s"]
        self.pub = self.create_publisher(Image, OBS_TOPIC, OBS_QOS)
        self.action_sub = self.create_subscription(Joy, ACTION_TOPIC, self._on_action, ACTION_QOS)
        # rate mode does not wait for answers, so it first waits for someone to answer: frames published
        # before a head is discovered reach no one (the observation topic keeps only the latest)
        self.head_deadline = time.monotonic() + p["wait_for_head_s"]
        self.head_found = self.mode != "rate"
        self.answers: dict[int, int] = {}
        self.ours = set(int(s) for s in self.stamps)
        self.next = 0
        self.done = False
        self.done_at: float | None = None
        self.sent_at = time.monotonic()
        self.warned_wait = False
        if self.mode == "rate":
            self.create_timer(1.0 / self.rate_hz, self._publish_next)
        else:
            self.create_timer(0.25, self._on_watchdog)
            self._publish_next()
        self.get_logger().info(f"playing {len(self.stamps)} observations from {path} ({self.mode})")

    def _publish_next(self) -> None:
        if not self.head_found:
            if self.pub.get_subscription_count() >= 1 and self.action_sub.get_publisher_count() >= 1:
                self.head_found = True
            elif time.monotonic() >= self.head_deadline:
                self.head_found = True
                self.get_logger().warning("no head discovered within wait_for_head_s: playing anyway")
            else:
                return
        if self.next >= len(self.stamps):
            if self.mode == "rate":
                if self.done_at is None:
                    self.done_at = time.monotonic() + self.answer_wait_s
                self.done = time.monotonic() >= self.done_at or len(self.answers) == len(self.stamps)
            return
        k = self.next
        self.pub.publish(observation_to_image(self.frames[k], int(self.stamps[k]), f"bag/{k}"))
        self.sent_at = time.monotonic()
        self.next += 1

    def _on_watchdog(self) -> None:
        if not self.done and not self.warned_wait and time.monotonic() - self.sent_at > self.patience_s:
            self.warned_wait = True
            self.get_logger().warning(f"observation {self.next} of {len(self.stamps)} has no answer after "
                                      f"{self.patience_s:g} s: is head_node running on this domain? (logged once)")

    def _on_action(self, msg: Joy) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        if stamp not in self.ours or len(msg.buttons) != 1:
            return  # not an answer to one of ours (another player, junk)
        self.answers[stamp] = int(msg.buttons[0])
        if self.mode == "lockstep" and self.next > 0 and stamp == int(self.stamps[self.next - 1]):
            if self.next >= len(self.stamps):
                self.done = True
            else:
                self._publish_next()

    def summary(self, interrupted: bool = False) -> tuple[str, list[str]]:
        """The result line and any warnings (for stderr)."""
        n, answered = len(self.stamps), len(self.answers)
        played = f"{self.next} of {n}" if interrupted else f"{n}"
        stop = f"interrupted after publishing {self.next} of {n} observations; " if interrupted else ""
        if answered == 0:
            return (f"{stop}no head answered any of {played} observations: is head_node running on this domain "
                    "(ROS_DOMAIN_ID)?"), []
        agree = [self.answers[s] == self.teacher_actions[s] for s in self.answers if s in self.teacher_actions]
        rate = f"{float(np.mean(agree)):.4f}" if agree else "n/a (no recorded teacher action for them)"
        unanswered = self.next - answered
        line = (f"{stop}answered {answered}/{n} observations ({unanswered} published ones unanswered); "
                f"action agreement with the teacher {rate} over the {answered} answered")
        warnings = []
        if unanswered and self.mode == "rate":
            warnings.append(f"warning: {unanswered} of {self.next} observations ({100 * unanswered / self.next:.1f} %) "
                            f"went unanswered at {self.rate_hz:g} Hz: the head is slower than the rate (the "
                            "observation topic keeps only the latest); lower the rate or use lockstep mode")
        return line, warnings


def _report(node: PlayerNode, stop) -> int:
    """The summary line (and warnings); exit code 1 if no frame was answered."""
    line, warnings = node.summary(interrupted=stop.is_set() and not node.done)
    print(line, flush=True)
    for warning in warnings:
        print(warning, file=sys.stderr, flush=True)
    return 0 if node.answers else 1


def main(args: list[str] | None = None) -> int:
    # SIGINT/SIGTERM only set a flag: no traceback wherever they land
    return run_node("player", PlayerNode, args, serve=lambda node, stop: spin_until(node, lambda: node.done or stop.is_set()),
                    finish=_report)


if __name__ == "__main__":
    sys.exit(main())
