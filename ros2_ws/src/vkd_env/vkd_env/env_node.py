"""``env_node``: serves a vkd pixel environment over ROS 2.

Topic contract (names and QoS in :mod:`vkd_env.topics`; ``docs/topics.md`` has the table):

* ``vkd/observation`` (``sensor_msgs/Image``, published): the stacked observation of one
  step, ``encoding="8UC4"``, 84x84, ``step=336``; channel k of a pixel is frame k of the
  stack (oldest first), i.e. ``data`` is the uint8 [84, 84, 4] transpose of the env's
  [4, 84, 84]. ``header.stamp`` is the step's stamp (unique, strictly increasing);
  ``header.frame_id`` is ``vkd/<env>/<episode>/<t>``. Reliable, transient-local, depth 1:
  a policy that (re)starts late still receives the observation it has to answer. If no action
  comes within ``resend_s`` the observation is published again (same stamp); the wait is reported
  as a pause (log, ``/diagnostics``), and a second answer to an applied step counts as a duplicate.
  When a new publisher appears on the action topic while an observation is pending, the observation
  is sent again once, ``REMATCH_GRACE_S`` later, if still unanswered (counted as ``rematched``): DDS
  matches the two directions of a pair separately, so a policy can receive the observation and answer
  before this node's reader has matched its writer, and that first answer is lost.
* ``vkd/image`` (``sensor_msgs/Image``, published with ``publish:=frames|both``): the step's newest
  frame alone, like a camera: ``frame_format:=mono8`` (default) the env's newest 84x84 grey frame
  (``obs[-1]``), ``rgb8`` the full-size render (600x400 CartPole, 500x500 Acrobot). Same stamp, frame
  id and QoS as the stacked observation, and re-sent with it; ``compressed:=true`` adds its
  ``compression`` form (``png``, lossless, the default; ``jpeg``, lossy) on ``vkd/image/compressed``
  (``sensor_msgs/CompressedImage``). Made by
  :mod:`vkd_env.images`; ``docs/cameras.md`` has the modes.
* ``vkd/action`` (``sensor_msgs/Joy``, subscribed): ``buttons[0]`` is the action,
  ``axes`` may carry the logits; ``header.stamp`` must equal the observation's stamp.
  Reliable, volatile, keep all.
* ``vkd/transition`` (``sensor_msgs/JointState``, published): what one step's action led to,
  stamped with that step's (the answered observation's) stamp: ``name`` = [reward, terminated,
  truncated, episode, t], ``position`` = their values (t counts from 0 within the episode),
  ``velocity`` = [the action applied].
  Reliable, depth 1000.
* ``vkd/episode`` (``diagnostic_msgs/DiagnosticArray``, published): one status per
  finished episode with keys return, length, terminated, truncated, seed, episode;
  stamped with the episode's last step. Reliable, depth 1000.
* ``vkd/reset`` (``std_srvs/Trigger``): abandon the episode (reported with aborted=true)
  and start the next one.
* ``/diagnostics``: steps/s, time spent waiting for actions, rejected actions by kind.

Modes: ``lockstep`` (default) publishes an observation, waits for the action whose stamp
answers it, then steps: it never advances without an action and never applies a stale
one. ``realtime`` steps at ``rate_hz`` holding the last valid action; late ticks are
counted as missed deadlines.

What is published per step (``publish``): ``stacked`` (default) the observation only, ``frames`` the
frame (and its compressed form) only, ``both`` all of them with one stamp. The lockstep is the same in
every mode: an action answers whatever it saw by that stamp. ``rgb8`` frames exist only from
gymnasium's own renderer, so ``frame_format:=rgb8`` renders with it whatever ``renderer`` says (logged
at start), and the stacked observations then come from the same render as the frames. ``frame_format``
and ``compressed`` need frames to publish: with ``publish:=stacked`` a non-default value is refused.

A managed (lifecycle) node (``env_node/get_state``, ``change_state``, ...): ``configure`` makes the env
and resets the next episode, ``activate`` publishes its observation and steps, ``deactivate`` pauses
(no step, no resend; actions are counted as ``ignored``; ``vkd/reset`` is refused), activating again
re-sends the pending observation with its stamp, ``cleanup`` ends the episode under way (reported with
aborted=true) and frees the env, ``shutdown`` exits 0. ``autostart:=true`` (default) walks configure ->
activate at start, so ``ros2 run vkd_env env_node`` serves at once. Each finished episode is logged at
INFO with its return and length (``episode 3 (seed 3): return 500 in 500 steps``).
"""
from __future__ import annotations

import sys
import time
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.event_handler import SubscriptionEventCallbacks
from sensor_msgs.msg import CompressedImage, Image, JointState, Joy
from std_srvs.srv import Trigger

from vkd_env.envs import GymPixelEnv, PixelEnv, _builtin, frame_tag, spec
from vkd_env.errors import VkdError
from vkd_env.images import COMPRESSIONS, frame_to_compressed, frame_to_image
from vkd_env.spin import ManagedNode, check_parameter_names, declare_checked, linger, publish_status, run_node, serve_until_done
from vkd_env.topics import (ACTION_QOS, ACTION_TOPIC, COMPRESSED_SUFFIX, EPISODE_QOS, EPISODE_TOPIC, IMAGE_TOPIC,
                            OBS_QOS, OBS_TOPIC, RESET_SERVICE, TRANSITION_FIELDS, TRANSITION_TOPIC, ns_to_stamp,
                            observation_to_image, stamp_to_ns)

# after a new action publisher matched: how long an answer already on its way gets before the pending
# observation goes out again (long enough that a head that heard it answers first, so no duplicate)
REMATCH_GRACE_S = 0.5
CHOICES = {"mode": ("lockstep", "realtime"), "renderer": ("fast", "gymnasium"),
           "publish": ("stacked", "frames", "both"), "frame_format": ("mono8", "rgb8"),
           "compression": COMPRESSIONS}
# (name, default, description, limits): every parameter typed and bounded; read-only (fixed at start)
PARAMETERS = (
    ("env", "cartpole", "environment: cartpole, acrobot, or a gymnasium id with rgb_array rendering and discrete "
                        "actions (e.g. LunarLander-v3; its frames are its own renders)", {}),
    ("seed", 0, "seed of episode 0; episode k resets with seed + k", dict(low=0, high=2**31 - 1)),
    ("episodes", 0, "episodes to run, then exit (0 = forever)", dict(low=0, high=10**9)),
    ("mode", "lockstep", "lockstep: step on each answering action; realtime: step at rate_hz", dict(choices=CHOICES["mode"])),
    ("rate_hz", 50.0, "step rate in realtime mode (Hz)", dict(low=0.1, high=10000.0)),
    ("renderer", "fast", "pixel renderer", dict(choices=CHOICES["renderer"])),
    ("resend_s", 1.0, "lockstep: publish the pending observation again after this long without its action "
                      "(a policy that lost it answers then); a wait this long is reported as a pause (s, > 0)",
     dict(low=0.01, high=3600.0)),
    ("publish", "stacked", "what each step publishes: stacked (the 4-frame observation), frames (the newest frame "
                           "alone, like a camera, on vkd/image) or both (one stamp)",
     dict(choices=CHOICES["publish"])),
    ("frame_format", "mono8", "frames: mono8 (the newest 84x84 grey frame) or rgb8 (the full-size render; "
                              "uses gymnasium's renderer)", dict(choices=CHOICES["frame_format"])),
    ("compressed", False, "frames: also publish each frame compressed on vkd/image/compressed", {}),
    ("compression", "png", "compressed:=true: png (lossless) or jpeg (quality 95, lossy: a policy served it may "
                           "act differently)", dict(choices=CHOICES["compression"])),
    ("autostart", True, "walk the lifecycle configure -> activate at start (false: stay unconfigured, publishing "
     "nothing, until configured and activated through env_node/change_state)", {}),
)


def served_topics(publish: str, compressed: bool) -> dict[str, type]:
    """The topics a ``publish`` mode serves, with their message types (all with ``OBS_QOS``)."""
    topics: dict[str, type] = {} if publish == "frames" else {OBS_TOPIC: Image}
    if publish != "stacked":
        topics[IMAGE_TOPIC] = Image
        if compressed:
            topics[IMAGE_TOPIC + COMPRESSED_SUFFIX] = CompressedImage
    return topics


def frame_messages(obs: np.ndarray, rgb: np.ndarray | None, stamp_ns: int, frame_id: str, *, stacked: bool,
                   frame_format: str | None, compressed: bool, compression: str = "png") -> dict[str, Image | CompressedImage]:
    """One step's messages by topic, all with the step's stamp and frame id: the stacked observation, the
    frame (``mono8``: ``obs[-1]``; ``rgb8``: the full-size render ``rgb``) and its ``compression`` form."""
    msgs: dict[str, Image | CompressedImage] = {}
    if stacked:
        msgs[OBS_TOPIC] = observation_to_image(obs, stamp_ns, frame_id)
    if frame_format is not None:
        frame = obs[-1] if frame_format == "mono8" else rgb
        msgs[IMAGE_TOPIC] = frame_to_image(frame, frame_format, stamp_ns, frame_id)
        if compressed:
            msgs[IMAGE_TOPIC + COMPRESSED_SUFFIX] = frame_to_compressed(frame, frame_format, stamp_ns, frame_id,
                                                                        fmt=compression)
    return msgs


def _check_frame_options(p: dict) -> None:
    """``frame_format`` and ``compressed`` describe frames: refused (by name) where none are published;
    ``compression`` describes compressed frames: refused without ``compressed:=true``."""
    if p["compression"] != "png" and not p["compressed"]:
        raise VkdError(f"parameter compression={p['compression']!r} has no effect without compressed:=true",
                       "add -p compressed:=true (and publish:=frames or both), or leave compression out")
    if p["publish"] != "stacked":
        return
    for name, default in (("frame_format", "mono8"), ("compressed", False)):
        if p[name] != default:
            raise VkdError(f"parameter {name}={p[name]!r} has no effect with publish:=stacked (no frames are "
                           "published)", f"add -p publish:=frames (or both), or leave {name} out")


class EnvNode(ManagedNode):
    """The environment over ROS 2; a managed (lifecycle) node: ``configure`` makes the env and resets the
    next episode, ``activate`` publishes its pending observation and steps, ``deactivate`` pauses (no
    step: actions are counted as ignored, no resend, realtime ticks skipped; activate re-sends the pending
    observation with its stamp), ``cleanup`` ends the episode under way (reported aborted, as
    ``vkd/reset`` does) and frees the env (a new configure starts the next episode), ``shutdown`` exits."""

    def __init__(self) -> None:
        super().__init__("env_node")
        p = {name: declare_checked(self, name, default, description, read_only=True, **limits)
             for name, default, description, limits in PARAMETERS}
        _check_frame_options(p)
        check_parameter_names(self)
        self.env_name, self.seed, self.episodes, self.mode = p["env"], int(p["seed"]), int(p["episodes"]), p["mode"]
        try:  # a builtin name, or a gymnasium id env_node can serve (unknown, no rgb_array, continuous: refused)
            self.task = spec(self.env_name)
        except VkdError as error:
            raise VkdError(f"parameter env={self.env_name!r}: {error.problem}", error.fix) from None
        self.builtin = _builtin(self.env_name)
        self.env_tag = frame_tag(self.env_name)  # the frame id's env part: vkd/<tag>/<episode>/<t>
        self.publish_mode, self.compressed, self.compression = p["publish"], bool(p["compressed"]), p["compression"]
        self.frame_format = None if self.publish_mode == "stacked" else p["frame_format"]
        self.rgb = self.frame_format == "rgb8"  # full-size frames exist only from gymnasium's renderer
        self.renderer = "gymnasium" if self.rgb else p["renderer"]
        self.env: PixelEnv | GymPixelEnv | None = None  # made by configure, freed by cleanup
        self.active = False
        self.n_actions = 0

        # one publisher per topic this mode serves; a step's messages go out (and are re-sent) together
        self.pubs = {topic: self.create_publisher(kind, topic, OBS_QOS)
                     for topic, kind in served_topics(self.publish_mode, self.compressed).items()}
        self.pending_msgs: dict[str, Image | CompressedImage] = {}
        self.pending: int | None = None
        self.episode_pub = self.create_publisher(DiagnosticArray, EPISODE_TOPIC, EPISODE_QOS)
        self.transition_pub = self.create_publisher(JointState, TRANSITION_TOPIC, EPISODE_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(Joy, ACTION_TOPIC, self._on_action, ACTION_QOS,
                                 event_callbacks=SubscriptionEventCallbacks(matched=self._on_action_matched))
        self.create_service(Trigger, RESET_SERVICE, self._on_reset)

        self.counts = {"steps": 0, "episodes": 0, "stale": 0, "duplicate": 0, "out_of_range": 0, "malformed": 0,
                       "missed_deadlines": 0, "resent": 0, "rematched": 0, "pauses": 0, "ignored": 0}
        self._rematch: tuple[float, int] | None = None  # (when, stamp): resend after a new action publisher
        self.resend_s = float(p["resend_s"])
        self.longest_pause_s = 0.0
        self.waits_ms: deque[float] = deque(maxlen=2000)
        self._applied = None  # stamp of the last step applied (a second answer to it is a duplicate)
        self._warned: set[str] = set()
        self.wait_s = 0.0
        self._last_stamp = 0
        self._diag_t, self._diag_steps = time.monotonic(), 0
        self.done = False
        self.episode = 0
        if self.mode == "realtime":
            self.period = 1.0 / float(p["rate_hz"])
            self.held_action = 0
            self._next_tick = time.monotonic() + self.period
            self.create_timer(self.period, self._on_tick)
        self.create_timer(1.0, self._publish_diagnostics)
        self.create_timer(min(0.25, self.resend_s / 2), self._on_watchdog)
        self.begin(bool(p["autostart"]))

    # --------------------------------------------------------------------- lifecycle
    def on_configure(self, state):
        def configure():
            if self.builtin is not None:
                self.env = PixelEnv(self.builtin, renderer=self.renderer, render_mode="rgb_array" if self.rgb else None)
                # full-size frames alone: the stacked observation (grey + resize, ~1 ms a step) is never sent
                self.env.observe = not (self.rgb and self.publish_mode == "frames")
            else:  # any gymnasium id: its own renders through the contract
                self.env = GymPixelEnv(self.env_name, render_mode="rgb_array" if self.rgb else None)
            self.n_actions = int(self.env.action_space.n)
            if self.episodes and self.episode >= self.episodes:
                self.done = True
            else:
                self._start_episode()  # published once active
            self.get_logger().info(f"configured {self.task.id}: episode {self.episode} (seed "
                                   f"{self.seed + self.episode}) waits for activate")
        return self.guarded("configure", state, configure)

    def on_activate(self, state):
        def activate():
            self.active = True
            now = time.monotonic()
            self.published_at = self.sent_at = now  # the time inactive was no wait for the policy
            if self.mode == "realtime":
                self._next_tick = now + self.period
            if self.pending is not None and not self.done:
                self._send_pending()  # the first observation, or the paused one again (same stamp)
            what = {"stacked": "stacked observations", "frames": f"{self.frame_format} frames",
                    "both": f"stacked observations and {self.frame_format} frames"}[self.publish_mode]
            what += f" (and their {self.compression.upper()})" if self.compressed else ""
            self.get_logger().info(f"serving {self.task.id} in {self.mode} mode, seed {self.seed}, "
                                   f"episodes {self.episodes or 'forever'}; publishing {what}")
            if self.rgb:
                self.get_logger().info("frame_format rgb8: rendering with gymnasium's renderer (the renderer parameter "
                                       "is not used), so the stacked observations come from the same render as the frames")
        return self.guarded("activate", state, activate)

    def on_deactivate(self, state):
        def deactivate():
            self.active = False
            self.get_logger().info(f"paused at episode {self.episode}, t {self.t}: no step until activated "
                                   "(actions are counted as ignored)")
        return self.guarded("deactivate", state, deactivate)

    def on_cleanup(self, state):
        def cleanup():
            if self.pending is not None and not self.done:  # the episode under way ends here
                self._finish_episode(self.pending, terminated=False, truncated=False, aborted=True, start_next=False)
            self._free()
        return self.guarded("cleanup", state, cleanup)

    def on_shutdown(self, state):
        return self.guarded("shutdown", state, self._free)

    def on_error(self, state):
        return self.guarded("error processing", state, self._free)

    def _free(self) -> None:
        self.active, self.pending, self.pending_msgs, self._rematch = False, None, {}, None
        if self.env is not None:
            self.env.close()
            self.env = None

    # --------------------------------------------------------------------- episode flow
    def _new_stamp(self) -> int:
        ns = max(self.get_clock().now().nanoseconds, self._last_stamp + 1)
        self._last_stamp = ns
        return ns

    def _start_episode(self) -> None:
        self.ep_seed = self.seed + self.episode
        obs, _ = self.env.reset(seed=self.ep_seed)
        self.ep_return, self.t = 0.0, 0
        self._publish_obs(obs)

    t = 0  # the step within the episode (before the first configure: none)

    def _publish_obs(self, obs: np.ndarray) -> None:
        """Make the pending step's messages and publish them (once active, for the first of an episode
        made by configure)."""
        self.pending = self._new_stamp()
        self.published_at = self.sent_at = time.monotonic()
        rgb = self.env.render() if self.frame_format == "rgb8" else None  # the render behind obs[-1], kept by the env
        self.pending_msgs = frame_messages(obs, rgb, self.pending, f"vkd/{self.env_tag}/{self.episode}/{self.t}",
                                           stacked=self.publish_mode != "frames", frame_format=self.frame_format,
                                           compressed=self.compressed, compression=self.compression)
        if self.active:
            self._send_pending()

    def _send_pending(self) -> None:
        """Publish the pending step's messages (again, for a resend: same stamp, same bytes)."""
        for topic, msg in self.pending_msgs.items():
            self.pubs[topic].publish(msg)

    def _on_action_matched(self, info) -> None:
        """A policy's action writer matched: an answer it sent before this may be lost (see module doc)."""
        if (info.current_count_change > 0 and self.mode == "lockstep" and self.active and not self.done
                and self.pending is not None):
            self._rematch = (time.monotonic() + min(REMATCH_GRACE_S, self.resend_s), self.pending)

    def _on_watchdog(self) -> None:
        """Lockstep: resend the pending observation to a policy that lost it, and report the pause."""
        if self.done or self.mode != "lockstep" or self.pending is None or not self.active:
            return
        now = time.monotonic()
        if self._rematch is not None and now >= self._rematch[0]:
            if self._rematch[1] == self.pending:  # still unanswered since the new writer matched
                self.counts["rematched"] += 1
                self._send_pending()
            self._rematch = None
        if now - self.sent_at >= self.resend_s:
            self.counts["resent"] += 1
            self.sent_at = now
            if self.counts["resent"] == 1 or self.counts["resent"] % 10 == 0:
                self.get_logger().warning(f"no action for observation {self.pending} after {now - self.published_at:.1f} s; "
                                          "waiting (is a policy running?), observation sent again")
            self._send_pending()

    def _step(self, action: int) -> None:
        waited = time.monotonic() - self.published_at
        self.wait_s += waited
        self.waits_ms.append(1000 * waited)
        if self.mode == "lockstep" and waited >= self.resend_s:
            self.counts["pauses"] += 1
            self.longest_pause_s = max(self.longest_pause_s, waited)
            self.get_logger().warning(f"resumed after a {waited:.1f} s pause waiting for the action of step {self.t}")
        step_stamp = self.pending
        self._applied = step_stamp
        obs, reward, terminated, truncated, _ = self.env.step(action)
        # a builtin: MAX_STEPS; a gymnasium id: its own limit, else NO_LIMIT_STEPS (as evaluate and trace cut it)
        truncated = truncated or self.t + 1 >= self.env.step_limit
        tr = JointState(name=TRANSITION_FIELDS,
                        position=[float(reward), float(terminated), float(truncated), float(self.episode), float(self.t)],
                        velocity=[float(action)])  # the action applied: a monitor needs no second topic
        tr.header.stamp = ns_to_stamp(step_stamp)
        self.transition_pub.publish(tr)
        self.t += 1
        self.ep_return += reward
        self.counts["steps"] += 1
        if terminated or truncated:
            self._finish_episode(step_stamp, terminated, truncated, aborted=False)
        else:
            self._publish_obs(obs)

    def _finish_episode(self, stamp: int, terminated: bool, truncated: bool, aborted: bool,
                        start_next: bool = True) -> None:
        values = {"return": self.ep_return, "length": self.t, "terminated": terminated, "truncated": truncated,
                  "seed": self.ep_seed, "episode": self.episode, "aborted": aborted}
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name=f"vkd/episode/{self.episode}",
                                  message=f"return {self.ep_return:g} in {self.t} steps", hardware_id=self.task.id,
                                  values=[KeyValue(key=k, value=str(v).lower() if isinstance(v, bool) else str(v)) for k, v in values.items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = ns_to_stamp(stamp)
        self.episode_pub.publish(msg)
        self.get_logger().info(f"episode {self.episode} (seed {self.ep_seed}): return {self.ep_return:g} in {self.t} steps"
                               + (" (aborted)" if aborted else ""))
        self.counts["episodes"] += 1
        self.episode += 1
        if self.episodes and self.episode >= self.episodes:
            self.done = True
            self.pending = None
            self.get_logger().info(f"finished {self.episode} episodes")
            return
        if start_next:
            self._start_episode()

    # --------------------------------------------------------------------- callbacks
    def _reject(self, kind: str, detail: str) -> None:
        self.counts[kind] += 1
        if kind not in self._warned or self.counts[kind] % 100 == 0:
            self._warned.add(kind)
            self.get_logger().warning(f"rejected action ({kind}, {self.counts[kind]} so far): {detail}")

    def _validate(self, msg: Joy) -> int | None:
        if len(msg.buttons) != 1:
            self._reject("malformed", f"buttons has {len(msg.buttons)} entries, expected exactly 1 (the action)")
            return None
        action = int(msg.buttons[0])
        if not 0 <= action < self.n_actions:
            self._reject("out_of_range", f"action {action} not in [0, {self.n_actions})")
            return None
        return action

    def _on_action(self, msg: Joy) -> None:
        action = self._validate(msg)  # junk is counted even after the last episode
        if action is None or self.done:
            return
        if not self.active:  # paused (or not configured): no step
            self.counts["ignored"] += 1
            return
        stamp = stamp_to_ns(msg.header.stamp)
        if self.mode == "realtime":
            self.held_action = action
            return
        if stamp != self.pending:
            if stamp == self._applied:
                self.counts["duplicate"] += 1  # e.g. a second answer to a resent observation (also stale)
            self._reject("stale", f"stamp {stamp} does not answer the pending observation {self.pending}")
            return
        self._step(action)

    def _on_tick(self) -> None:
        if self.done or not self.active:
            return
        now = time.monotonic()
        if now - self._next_tick > self.period:
            self.counts["missed_deadlines"] += 1
        self._next_tick = max(self._next_tick + self.period, now)
        self._step(self.held_action)

    def _on_reset(self, _request, response):
        if self.done:
            response.success, response.message = False, "all episodes are done"
            return response
        if not self.active:
            response.success, response.message = False, f"env_node is {self.state}: activate it first"
            return response
        self._finish_episode(self.pending, terminated=False, truncated=False, aborted=True)
        response.success, response.message = True, f"episode {self.episode} started (seed {self.seed + self.episode})"
        return response

    def linger(self, stop) -> None:
        """After the last episode: final diagnostics, a moment for late subscribers, then wait (bounded)
        until every reliable subscriber has acknowledged the episode results and transitions."""
        self._publish_diagnostics()
        linger(self, (self.episode_pub, self.transition_pub), stop, spin_s=1.0)

    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        rate = (self.counts["steps"] - self._diag_steps) / max(now - self._diag_t, 1e-9)
        self._diag_t, self._diag_steps = now, self.counts["steps"]
        waits = np.array(self.waits_ms) if self.waits_ms else np.zeros(1)
        values = {"steps_per_s": f"{rate:.1f}", "wait_for_action_s": f"{self.wait_s:.3f}",
                  "mean_wait_ms": f"{1000 * self.wait_s / max(self.counts['steps'], 1):.3f}",
                  "wait_p50_ms": f"{np.percentile(waits, 50):.3f}", "wait_p99_ms": f"{np.percentile(waits, 99):.3f}",
                  "longest_pause_s": f"{self.longest_pause_s:.2f}",
                  **{k: str(v) for k, v in self.counts.items()}, "state": self.state, "mode": self.mode,
                  "env": self.task.id,
                  "publish": self.publish_mode, "frame_format": self.frame_format or "none", "renderer": self.renderer}
        rejected = self.counts["stale"] + self.counts["out_of_range"] + self.counts["malformed"]
        message = f"{rejected} rejected actions" if rejected else "ok"
        if not self.active and not self.done:
            message = f"{self.state}: paused, no step ({self.counts['ignored']} actions ignored); " + message
        publish_status(self, self.diag_pub, "vkd/env_node", DiagnosticStatus.WARN if rejected else DiagnosticStatus.OK,
                       message, values)


def main(args: list[str] | None = None) -> int:
    return run_node("env_node", EnvNode, args, serve_until_done)


if __name__ == "__main__":
    sys.exit(main())
