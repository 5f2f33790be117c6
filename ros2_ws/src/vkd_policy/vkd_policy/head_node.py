"""``head_node``: deploys a composed student (frozen encoder + head) over ROS 2.

``ros2 run vkd_policy head_node --ros-args -p head:=angle``

* ``input:=stacked`` (default): subscribes ``vkd/observation`` (``sensor_msgs/Image``, 8UC4 84x84,
  see env_node) and publishes for each valid one a ``sensor_msgs/Joy`` on ``vkd/action``:
  ``header.stamp`` = the observation's stamp, ``header.frame_id`` = the head serving, ``axes`` = the
  logits, ``buttons`` = [argmax];
* ``input:=frames``: subscribes single camera frames on ``image_topic`` (``sensor_msgs/Image``: mono8,
  8UC1, rgb8, 8UC3, bgr8, rgba8, bgra8, any size from 8x8 to below ``MAX_PIXELS``) and on
  ``image_topic + "/compressed"`` (``sensor_msgs/CompressedImage``, PNG or JPEG), converts each with
  the checkpoint's observation contract (``policy.contract``), stacks them here and answers each
  frame as above, stamped with the frame's stamp. The stack restarts (reset padding, as after an env
  reset) on the first frame, a new episode in an env_node frame id ``vkd/<env>/<episode>/<t>``, a
  ``~/reset_stack`` call (``std_srvs/Trigger``), a stamp earlier than the last one (warned), for
  frames without env_node's episode ids a stamp more than ``stack_timeout_s`` after the last one
  (header stamps, not arrival times: a replayed stream behaves as it was recorded), and a change of
  frame size (warned). A frame with the last one's stamp, frame id and bytes is a resend: answered
  again from the same stack, never decoded or pushed twice; the same stamp with other bytes is a new frame
  (counted as ``repeated_stamps``, warned: the stream does not set ``header.stamp``);
* parameters: ``head`` (teacher|d512|d16|d8|angle|amplitude), ``env`` (a builtin name or any gymnasium id),
  ``teacher_checkpoint`` (empty: the shipped ``models/teachers/<env>_seed0.pt``), ``head_checkpoint``
  (one file, used whatever ``head`` is; empty: the one for ``head`` in ``heads_dir``), ``heads_dir``
  (one checkpoint per head, ``<heads_dir>/<env>_seed0_<head>.pt`` or ``<heads_dir>/<head>/best.pt``;
  empty: the shipped ``models/heads``), ``backend`` (fused|default.qubit|lightning.qubit), ``device``
  (cpu|cuda), ``threads`` (torch CPU threads, default 1: the env runs beside it), ``input``
  (stacked|frames), ``image_topic`` (default ``vkd/image``), ``stack_timeout_s`` (default 1.0),
  ``autostart`` (default true);
* a managed (lifecycle) node: ``configure`` loads and checks the checkpoints (a failure stays
  ``unconfigured``, the reason logged and on ``/diagnostics``), ``activate`` starts answering,
  ``deactivate`` stops (frames still counted, as ``ignored``; the policy stays loaded), ``cleanup``
  frees the policy, ``shutdown`` ends the process (exit 0). ``autostart:=true`` walks configure ->
  activate at start, and while that first configure has failed a parameter set that loads is
  configured and activated at once; ``autostart:=false`` stays ``unconfigured`` until told. A
  transition the state does not allow is refused and logged with the transitions it allows;
* changing ``head`` (or a checkpoint, ``heads_dir``, backend, device) at runtime, active or inactive,
  loads the new policy inside the parameter callback, which the single-threaded executor never runs in
  the middle of a frame: the swap happens between two frames, no action dropped or doubled. A value
  that is invalid or whose checkpoint does not load is refused with the reason and the old head keeps
  serving. With ``head_checkpoint`` empty, switching heads is one ``ros2 param set /head_node head d8``
  (the shipped heads, or ``heads_dir``); with it set, ``head`` alone is refused unless that file holds
  the new head, and the reason says how to switch (docs/heads.md);
* a malformed observation (wrong encoding, size or data length) or frame (also: a step shorter than
  a row, corrupt or oversized PNG/JPEG bytes) is counted by kind, logged once per kind, and gets no
  action; the node never dies on input;
* ``/diagnostics`` (1 Hz): per-frame latency p50/p99 (receive -> publish), frames, actions,
  ignored frames (not active), malformed counts, stack restarts by reason (frames input), the lifecycle
  ``state``, and what is missing while unconfigured;
* SIGINT/SIGTERM only set a stop flag (``init_with_stop_flag``): the executor finishes the callback
  it is in, the context is shut down only after spinning ends, so a stop never lands on a publish
  with an invalid context; exit code 0, no traceback.

Until its checkpoints exist the node stays *unconfigured* (its autostart configure failed): it logs
which checkpoint is missing and how to make it, reports the same on ``/diagnostics``, publishes
nothing, keeps its parameters queryable, and never crashes; setting a checkpoint that loads makes it
serve. ``docs/operating.md`` shows the lifecycle and params files at work.
"""
from __future__ import annotations

import re
import sys
import time
from collections import deque
from pathlib import Path
from typing import Callable

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import NameValidationException
from sensor_msgs.msg import CompressedImage, Image, Joy
from std_srvs.srv import Trigger

from vkd_env.contract import FrameStack, ObservationContract
from vkd_env.envs import spec
from vkd_env.errors import VkdError
from vkd_env.images import KINDS, compressed_to_array, image_to_array
from vkd_env.spin import (ManagedNode, check_parameter_names, declare_checked, one_line, param_problem, publish_status,
                          run_node, try_publish)
from vkd_env.topics import (ACTION_QOS, ACTION_TOPIC, COMPRESSED_SUFFIX, IMAGE_TOPIC, OBS_SUB_QOS, OBS_TOPIC,
                            image_to_observation, stamp_to_ns)
from vkd_policy import paths
from vkd_policy.readout import check_readout, configure_readout

HEADS = ("teacher", "d512", "d16", "d8", "angle", "amplitude")
BACKENDS = ("fused", "default.qubit", "lightning.qubit")
DEVICES = ("cpu", "cuda")
INPUTS = ("stacked", "frames")
TRANSPORTS = ("any", "raw", "compressed")
CHOICES = {"head": HEADS, "backend": BACKENDS, "device": DEVICES, "input": INPUTS,
           "image_transport": TRANSPORTS}
RELOAD = ("head", "env", "teacher_checkpoint", "head_checkpoint", "heads_dir", "backend", "device", "shots", "noise",
          "device_model", "readout_seed")
# (name, default, description, limits, read_only)
PARAMETERS = (
    ("head", "angle", "which head serves actions", dict(choices=HEADS), False),
    ("env", "cartpole", "environment the checkpoints belong to: cartpole, acrobot, or a gymnasium id "
     "(e.g. LunarLander-v3)", {}, False),
    ("teacher_checkpoint", "", "teacher checkpoint (frozen encoder); empty: the shipped one", {}, False),
    ("head_checkpoint", "", "distilled head checkpoint, used whatever `head` is; empty: the one for `head` in "
     "heads_dir", {}, False),
    ("heads_dir", "", "one checkpoint per head: <heads_dir>/<env>_seed0_<head>.pt or <heads_dir>/<head>/best.pt, so "
     "setting `head` alone switches heads; empty: the shipped models/heads", {}, False),
    ("backend", "fused", "VQC simulator", dict(choices=BACKENDS), False),
    ("device", "cpu", "torch device", dict(choices=DEVICES), False),
    ("shots", 0, "VQC heads: each <Z> from this many joint samples per frame, as hardware measures (0: exact)",
     dict(low=0, high=1_000_000), False),
    ("noise", "", "VQC heads: a noise model KEY=VALUE,... (depol, depol2, amp, phase, readout; '': none), "
     "simulated exactly (vkd_policy.noise)", {}, False),
    ("device_model", "", "VQC heads: an IBM fake backend (e.g. FakeTorino) whose calibration gives the noise "
     "(the fast route, docs/hardware.md; '': none)", {}, False),
    ("readout_seed", 0, "seed of the shot sampler and of the device model's transpilation", dict(low=0, high=2**31 - 1),
     False),
    ("threads", 1, "torch CPU threads (the env runs beside it)", dict(low=1, high=256), True),
    ("input", "stacked", "stacked: 8UC4 observations on vkd/observation; frames: single camera frames on image_topic",
     dict(choices=INPUTS), True),
    ("image_topic", IMAGE_TOPIC, "frames input: the sensor_msgs/Image topic (its CompressedImage form on "
     f"<image_topic>{COMPRESSED_SUFFIX})", {}, True),
    ("image_transport", "any", "frames input: which topic to read, raw (image_topic), compressed "
     f"(<image_topic>{COMPRESSED_SUFFIX}) or any (both: a frame is answered once, from the first copy)",
     dict(choices=TRANSPORTS), True),
    ("stack_timeout_s", 1.0, "frames input: frames whose header stamps are further apart restart the stack",
     dict(low=0.001, high=3600.0), False),
    ("autostart", True, "walk the lifecycle configure -> activate at start (false: stay unconfigured until "
     "configured and activated through head_node/change_state)", {}, True),
)
SPECS = {name: (default, limits) for name, default, _, limits, _ in PARAMETERS}


class Unconfigured(Exception):
    """A checkpoint the configuration needs is missing: the message says which and how to get it."""


def head_checkpoint_candidates(cfg: dict) -> list[Path]:
    """Where the head checkpoint for ``cfg`` is looked for, first match wins (empty for the teacher):
    ``head_checkpoint`` if set, else ``<heads_dir>/<env>_seed0_<head>.pt`` then ``<heads_dir>/<head>/best.pt``
    (what ``vkd distill --out <heads_dir>/<head>`` writes), else the shipped ``models/heads/<env>_seed0_<head>.pt``."""
    env, head = cfg["env"], cfg["head"]
    if head == "teacher":
        return []
    if cfg["head_checkpoint"]:
        return [Path(cfg["head_checkpoint"])]
    if cfg.get("heads_dir"):
        folder = Path(cfg["heads_dir"]).expanduser()
        return [folder / paths.default_head_path(env, head).name, folder / head / "best.pt"]
    return [paths.default_head_path(env, head)]


def build_policy(cfg: dict):
    """Load the policy ``cfg`` asks for, or raise Unconfigured / VkdError naming the problem."""
    env, head = cfg["env"], cfg["head"]
    teacher = Path(cfg["teacher_checkpoint"] or paths.default_teacher_path(env))
    candidates = head_checkpoint_candidates(cfg)
    head_path = next((p for p in candidates if p.is_file()), None)
    missing = [] if teacher.is_file() else [f"teacher checkpoint {teacher}"]
    if candidates and head_path is None:
        missing.append(f"head checkpoint {' (or '.join(map(str, candidates))}{')' * (len(candidates) - 1)}")
    if missing:
        raise Unconfigured(
            f"unconfigured: missing {' and '.join(missing)}. Make a teacher with "
            f"`vkd teacher --env {env} --seed 0 --route staged --out {teacher}` and a head with "
            f"`vkd distill --bag BAG --head {head} --out DIR` (then copy DIR/best.pt there), "
            "or set teacher_checkpoint/head_checkpoint/heads_dir.")
    if cfg["device"] == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise VkdError("device=cuda but no CUDA device is available", "use device:=cpu")
    from vkd_policy.policy import load_policy

    task = spec(env)  # the env's own id and action count, not a table of task names
    n_actions = task.n_actions
    if head == "teacher":
        policy = load_policy(teacher, device=cfg["device"], expect_head="teacher", expect_actions=n_actions)
    else:
        policy = load_policy(head_path, teacher=teacher, backend=cfg["backend"], device=cfg["device"],
                             expect_head=head, expect_actions=n_actions)
    if policy.metadata["env_id"] != task.id:
        raise VkdError(f"the checkpoint is for {policy.metadata['env_id']}, not {task.id}", f"set env or use a {env} checkpoint")
    policy.readout = configure_readout(policy.head, cfg["shots"], cfg["noise"], cfg["device_model"], cfg["readout_seed"])
    return policy


# ------------------------------------------------------------------------- frames input
#: Why the frame stack restarted (``stack_restarts_<reason>`` on /diagnostics), in the order checked:
#: the first frame, the first frame after a swap to a head with another observation contract, a
#: ``~/reset_stack`` call, a new episode in the frame id, a stamp earlier than the last, a gap over
#: ``stack_timeout_s`` (streams without episode ids only), a new frame size.
RESTART_REASONS = ("first", "contract", "service", "episode", "backwards", "gap", "size")
#: Frames with a side shorter than this are refused as ``size``: the contract would resize a 1x1
#: frame to a uniform 84x84 one, which no policy was trained on (a broken camera, not an image).
MIN_SIDE = 8
_ENV_FRAME_ID = re.compile(r"vkd/([^/]+)/(\d+)/(\d+)", re.ASCII)
#: (height, width, encoding) of a raw frame: a change mid-stream restarts the stack.
Layout = tuple[int, int, str]
#: A frame reader of :mod:`vkd_env.images`: message -> (uint8 [H, W, C], encoding), ValueError by kind.
Reader = Callable[[Image | CompressedImage], tuple[np.ndarray, str]]


def episode_of(frame_id: str) -> str | None:
    """``"<env>/<episode>"`` of an env_node frame id ``vkd/<env>/<episode>/<t>``; None for any other id."""
    match = _ENV_FRAME_ID.fullmatch(frame_id)
    return f"{match[1]}/{match[2]}" if match else None


def resend_key(msg: Image | CompressedImage) -> tuple:
    """What a resend repeats exactly: frame id, layout (encoding, size, step; a compressed frame's
    format) and bytes."""
    if isinstance(msg, CompressedImage):
        return msg.header.frame_id, msg.format, msg.data
    return msg.header.frame_id, msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian, msg.data


def malformed_kind(error: Exception) -> str:
    """The kind a frame reader's ``ValueError`` names first (``vkd_env.images.KINDS``), else ``other``."""
    word = str(error).split(" ", 1)[0].rstrip(":")
    return word if word in KINDS else "other"


class FrameStream:
    """The observation stack of a stream of single frames, and when it restarts (no ROS in here).

    ``is_resend`` first (a resend is answered from :attr:`current` and never pushed), then
    ``restart_reason`` for a new frame, then ``push`` with it.
    """

    def __init__(self, contract: ObservationContract, timeout_ns: int, first: str = "first") -> None:
        self.contract = contract
        self.timeout_ns = timeout_ns
        self.first = first  # the reason of this stream's first restart ("contract" after a swap)
        self.last_key: tuple | None = None  # resend_key of the last pushed frame (a resend repeats it all)
        self.current: np.ndarray | None = None  # the stack after the last pushed frame
        self.last_stamp: int | None = None
        self.last_transport: str | None = None  # raw|compressed: the topic the last pushed frame came on
        self.episode: str | None = None  # the last episode a frame id named
        self.layout: Layout | None = None
        self.reset_requested = False
        self._stack = FrameStack(contract)

    def is_resend(self, stamp_ns: int, key: tuple | None = None) -> bool:
        """Whether a frame stamped ``stamp_ns`` is the last pushed frame sent again (with its
        :func:`resend_key` given: also the same id, layout and bytes, so a stream that never sets its
        stamps is not frozen, and a copy with a broken header is read, and refused, as a new frame)."""
        if self.current is None or stamp_ns != self.last_stamp:
            return False
        return key is None or key == self.last_key

    def is_other_transport_copy(self, stamp_ns: int, transport: str) -> bool:
        """The last pushed frame arriving on the other topic (a publisher that sends raw and compressed,
        as image_transport does): not a new frame, and not a resend to answer (that would answer twice)."""
        return self.is_resend(stamp_ns) and transport != self.last_transport

    def restart_reason(self, stamp_ns: int, episode: str | None, layout: Layout) -> str | None:
        """Why a new frame restarts the stack (one of :data:`RESTART_REASONS`), or None if it is pushed."""
        if self.current is None:
            return self.first
        if self.reset_requested:
            return "service"
        if episode is not None and self.episode is not None and episode != self.episode:
            return "episode"
        if stamp_ns < self.last_stamp:
            return "backwards"
        # a gap means a new stream only where nothing else says so: with env_node's episode ids the episode
        # rule restarts the stack, and a slow answer (a head swap loading) must not restart it mid-episode
        if episode is None and stamp_ns - self.last_stamp > self.timeout_ns:
            return "gap"
        if layout[:2] != self.layout[:2]:
            return "size"
        # an encoding change alone (rgb8 raw and its PNG decoded as bgr8, a camera switching to mono8) is
        # not a new stream: the contract turns every encoding of one picture into the same grey frame
        return None

    def push(self, frame: np.ndarray, stamp_ns: int, episode: str | None, layout: Layout, restart: bool,
             transport: str = "raw", key: tuple | None = None) -> np.ndarray:
        """Add a converted frame (``restart``: pad the stack with it); the new uint8 [stack, H, W]."""
        self.current = self._stack.reset(frame) if restart else self._stack.push(frame)
        self.last_stamp, self.layout, self.reset_requested = stamp_ns, layout, False
        self.last_transport, self.last_key = transport, key
        if episode is not None:
            self.episode = episode
        return self.current


class HeadNode(ManagedNode):
    """Subscribes to observations (or frames it stacks), publishes one stamped action (and logits) for each
    while ``active``; a managed (lifecycle) node, see the module doc."""

    def __init__(self) -> None:
        super().__init__("head_node")
        for name, default, description, limits, read_only in PARAMETERS:  # a bad value: VkdError naming it
            declare_checked(self, name, default, description, read_only=read_only, **limits)
        check_parameter_names(self)
        check_readout(*(self.get_parameter(k).value for k in ("shots", "noise", "device_model")))  # refused at start
        env = self.get_parameter("env").value
        try:  # a builtin name or a gymnasium id with rgb_array rendering and discrete actions
            spec(env)
        except VkdError as error:
            raise VkdError(f"parameter env={env!r}: {error.problem}", error.fix) from None
        self.input = str(self.get_parameter("input").value)
        self.stack_timeout_s = float(self.get_parameter("stack_timeout_s").value)
        self.policy = None
        self.active = False  # answering: the lifecycle state is active (and a policy is loaded)
        self.problem = ""
        self._staged: tuple[dict, object] | None = None  # (cfg, policy) a parameter set loaded for configure
        self._ignoring_since: int | None = None  # the ignored count when this stretch of not answering began
        self.counts = {"frames": 0, "actions": 0, "ignored": 0, "malformed": 0, "swaps": 0, "nonfinite_logits": 0,
                       "publish_failed": 0}
        self.malformed_kinds: dict[str, int] = {}
        self.restarts = dict.fromkeys(RESTART_REASONS, 0)
        self.stream: FrameStream | None = None  # frames input: made for the serving policy's contract
        self.latency_ms: deque[float] = deque(maxlen=1000)
        self._action_pub = self.create_publisher(Joy, ACTION_TOPIC, ACTION_QOS)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        if self.input == "stacked":
            self.create_subscription(Image, OBS_TOPIC, self._on_observation, OBS_SUB_QOS)
        else:
            self.counts["resends"] = 0
            self.counts["decoded"] = 0  # frames read (a resend or a copy on the other topic is not)
            self.counts["other_transport_copies"] = 0
            self.counts["repeated_stamps"] = 0
            self._subscribe_frames(str(self.get_parameter("image_topic").value),
                                   str(self.get_parameter("image_transport").value))
        import torch  # after every parameter check: a refused value exits at once

        torch.set_num_threads(max(1, int(self.get_parameter("threads").value)))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self.create_timer(1.0, self._publish_diagnostics)
        self.begin(bool(self.get_parameter("autostart").value))

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state) -> object:
        return self.guarded("configure", state, self._load)

    def on_activate(self, state) -> object:
        def activate():
            self.active, self._ignoring_since = True, None
            cfg = self._config()
            self.get_logger().info(f"serving head {cfg['head']} ({cfg['env']}, backend {cfg['backend']}, {cfg['device']})")
        return self.guarded("activate", state, activate)

    def on_deactivate(self, state) -> object:
        def deactivate():
            self.active = False
            self.get_logger().info("inactive: the policy stays loaded, frames are not answered (counted as ignored)")
        return self.guarded("deactivate", state, deactivate)

    def on_cleanup(self, state) -> object:
        return self.guarded("cleanup", state, self._free)

    def on_shutdown(self, state) -> object:
        return self.guarded("shutdown", state, self._free)

    def on_error(self, state) -> object:
        return self.guarded("error processing", state, self._free)

    def _load(self) -> str | None:
        """configure: load and check the checkpoints the parameters name; the reason if that fails."""
        cfg = self._config()
        staged, self._staged = self._staged, None
        try:
            policy = staged[1] if staged is not None and staged[0] == cfg else build_policy(cfg)
        except Exception as error:  # noqa: BLE001 - any checkpoint failure leaves the node unconfigured, never dead
            self.policy, self.problem = None, _reason(error)
            return self.problem
        self.policy, self.problem, self.stream = policy, "", None
        self.get_logger().info(f"configured head {cfg['head']} ({cfg['env']}, backend {cfg['backend']}, {cfg['device']}; "
                               f"read-out {policy.readout})")
        return None

    def _free(self) -> None:
        self.active, self.policy, self.stream, self._staged, self.problem = False, None, None, None, ""
        self.get_logger().info("policy freed")

    def _serving(self) -> bool:
        """Whether a frame is answered; if not, it is counted as ignored (logged once per stretch)."""
        if self.active:
            return True
        self.counts["ignored"] += 1
        if self._ignoring_since is None:
            self._ignoring_since = self.counts["ignored"]
            self.get_logger().info(f"not answering: head_node is {self.state} (frames counted as ignored on /diagnostics)")
        return False

    def _subscribe_frames(self, topic: str, transport: str) -> None:
        """Subscribe raw and/or compressed frames on ``topic`` and serve ``~/reset_stack``; VkdError for a bad name."""
        try:
            if transport in ("any", "raw"):
                self.create_subscription(Image, topic, self._on_image, OBS_SUB_QOS)
            if transport in ("any", "compressed"):
                self.create_subscription(CompressedImage, topic + COMPRESSED_SUFFIX, self._on_compressed, OBS_SUB_QOS)
        except NameValidationException as error:
            raise VkdError(f"parameter image_topic={topic!r} is not a valid topic name ({str(error).splitlines()[0]})",
                           f"pass -p image_topic:=TOPIC, a ROS topic name (default {IMAGE_TOPIC!r})") from None
        self.create_service(Trigger, "~/reset_stack", self._on_reset_stack)

    def _config(self, **override) -> dict:
        cfg = {name: self.get_parameter(name).value for name in RELOAD}
        cfg.update(override)
        return cfg

    def _on_set_parameters(self, params) -> SetParametersResult:
        """Active or inactive: a head swap, loaded before anything changes (refused with the reason, the old
        head kept, if it does not load). Unconfigured: configuration that ``configure`` will load, except
        while autostart still waits for a loadable configuration (its first configure failed): then the set
        is loaded and checked now and the node walks configure -> activate right after it."""
        changes = {}
        for p in params:
            if p.name in SPECS:
                default, limits = SPECS[p.name]
                problem = param_problem(p.name, p.value, default, **limits)
                if problem:
                    return SetParametersResult(successful=False, reason=problem)
            if p.name in RELOAD:
                changes[p.name] = p.value
        timeout = next((float(p.value) for p in params if p.name == "stack_timeout_s"), None)
        state = self.state
        if not changes or (state == "unconfigured" and not self.autostart_pending):
            self._set_stack_timeout(timeout)
            return SetParametersResult(successful=True)
        if state not in ("unconfigured", "inactive", "active"):
            return SetParametersResult(successful=False, reason=f"head_node is {state}")
        cfg = self._config(**changes)
        try:
            policy = build_policy(cfg)  # loaded before anything changes: a failure leaves the old head serving
        except Exception as error:  # noqa: BLE001 - a checkpoint that does not load is a refused value
            reason = _reason(error) + self._switch_hint(changes)
            if state != "unconfigured":  # the node keeps serving: "unconfigured" would say otherwise
                reason = reason.removeprefix("unconfigured: ")
            self.get_logger().warning(f"refused {changes}: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        self._set_stack_timeout(timeout)
        if state == "unconfigured":  # autostart: configure takes it once the set is applied
            self._staged = (cfg, policy)
            return SetParametersResult(successful=True)
        self.policy, self.problem = policy, ""
        self.counts["swaps"] += 1
        self.get_logger().info(f"now serving head {cfg['head']} (backend {cfg['backend']}, {cfg['device']}; "
                               f"read-out {policy.readout})"
                               + ("" if state == "active" else f"; {state}: answers once active"))
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, _params) -> None:
        if self._staged is not None and self.state == "unconfigured" and self.autostart_pending:
            self.walk_up()

    def _switch_hint(self, changes: dict) -> str:
        """For ``head`` set alone while ``head_checkpoint`` names one file: how switching is one command."""
        pinned = self.get_parameter("head_checkpoint").value
        if "head" not in changes or "head_checkpoint" in changes or not pinned:
            return ""
        return (f"; head_checkpoint={pinned} is used whatever head is set: to switch heads with one `ros2 param "
                "set /head_node head NAME`, clear it (`ros2 param set /head_node head_checkpoint ''`) and keep one "
                "checkpoint per head in heads_dir (<heads_dir>/<env>_seed0_<head>.pt or <heads_dir>/<head>/best.pt; "
                "empty: the shipped models/heads), see docs/heads.md")

    def _set_stack_timeout(self, seconds: float | None) -> None:
        if seconds is not None:
            self.stack_timeout_s = seconds
            if self.stream is not None:
                self.stream.timeout_ns = round(seconds * 1e9)

    def _malformed(self, kind: str, detail: str, what: str = "observation") -> None:
        self.counts["malformed"] += 1
        self.malformed_kinds[kind] = self.malformed_kinds.get(kind, 0) + 1
        if self.malformed_kinds[kind] == 1:
            self.get_logger().warning(f"malformed {what} ({kind}): {detail}; no action sent (logged once per kind)")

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
        if not self._serving():
            return
        self._answer(obs, msg.header.stamp, start)

    def _on_image(self, msg: Image) -> None:
        self._on_frame(msg, image_to_array, "raw")

    def _on_compressed(self, msg: CompressedImage) -> None:
        self._on_frame(msg, compressed_to_array, "compressed")

    def _on_reset_stack(self, _request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        if self.stream is not None:
            self.stream.reset_requested = True
        response.success, response.message = True, "the next frame restarts the stack"
        return response

    def _on_frame(self, msg: Image | CompressedImage, read: Reader, transport: str) -> None:
        """One frame: a resend (the last pushed frame again) is answered from its stack before any decoding;
        any other is checked, decoded, pushed and answered."""
        start = time.perf_counter()
        self.counts["frames"] += 1
        stamp = stamp_to_ns(msg.header.stamp)
        if self.stream is not None and self.stream.is_other_transport_copy(stamp, transport):
            self.counts["other_transport_copies"] += 1  # the same frame on the other topic: answered once already
            return
        key = resend_key(msg)
        if self.active and self._stream().is_resend(stamp, key):
            self.counts["resends"] += 1  # the same id and bytes as the last pushed frame: its stack, not decoded again
            self._answer(self.stream.current, msg.header.stamp, start)
            return
        try:
            pixels, encoding = read(msg)  # every size is checked before anything is allocated
            height, width = pixels.shape[:2]
            if min(height, width) < MIN_SIDE:
                raise ValueError(f"size {width}x{height} is smaller than {MIN_SIDE}x{MIN_SIDE}")
        except ValueError as error:
            self._malformed(malformed_kind(error), str(error), "frame")
            return
        except Exception as error:  # noqa: BLE001 - a decoder failing on hostile bytes is bad input, never a crash
            self._malformed("compressed" if isinstance(msg, CompressedImage) else "other",
                            f"{type(error).__name__}: {' '.join(str(error).split())[:200]}", "frame")
            return
        self.counts["decoded"] += 1
        if not self._serving():
            return
        stream = self._stream()
        if stream.is_resend(stamp):  # the same stamp, another frame: the publisher does not stamp its frames
            self.counts["repeated_stamps"] += 1
            if self.counts["repeated_stamps"] in (1, 1000):
                self.get_logger().warning(f"frames with the same stamp {stamp} but other contents ({self.counts['repeated_stamps']} "
                                          "so far): each is answered as a new frame; set header.stamp in the publisher")
        try:
            frame = stream.contract.frame(pixels, encoding)
        except ValueError as error:
            self._malformed(malformed_kind(error), str(error), "frame")
            return
        episode, layout = episode_of(msg.header.frame_id), (int(height), int(width), encoding)
        reason = stream.restart_reason(stamp, episode, layout)
        if reason is not None:
            self._restarted(reason, stream.layout, layout)
        self._answer(stream.push(frame, stamp, episode, layout, restart=reason is not None, transport=transport,
                                 key=key), msg.header.stamp, start)

    def _stream(self) -> FrameStream:
        """The frame stack for the serving policy's contract (a head with another contract starts a new one)."""
        contract = self.policy.contract
        if self.stream is None or self.stream.contract != contract:  # its first frame counts the restart, once
            self.stream = FrameStream(contract, round(self.stack_timeout_s * 1e9),
                                      first="first" if self.stream is None else "contract")
        return self.stream

    def _restarted(self, reason: str, old: Layout | None, new: Layout) -> None:
        self.restarts[reason] += 1
        n = self.restarts[reason]
        if reason in ("size", "backwards") and (n == 1 or n % 1000 == 0):
            what = (f"frame size changed mid-stream ({old[1]}x{old[0]} {old[2]} -> {new[1]}x{new[0]} {new[2]}"
                    if reason == "size" else "frame stamps went backwards (")
            self.get_logger().warning(f"{what}; {n} so far): the stack restarts")

    def _answer(self, obs: np.ndarray, stamp, start: float) -> None:
        """The policy's action for ``obs`` as a Joy stamped ``stamp`` (none for non-finite logits)."""
        logits = self.policy.logits(obs)[0]
        if not np.all(np.isfinite(logits)):
            self.counts["nonfinite_logits"] += 1
            if self.counts["nonfinite_logits"] == 1 or self.counts["nonfinite_logits"] % 1000 == 0:
                self.get_logger().error(f"head {self.policy.metadata['head']} gave non-finite logits {logits.tolist()} "
                                        f"({self.counts['nonfinite_logits']} so far); no action sent (its weights are "
                                        "NaN/inf or it overflowed: check the checkpoint)")
            return
        action = Joy()
        action.header.stamp = stamp
        action.header.frame_id = str(self.policy.metadata["head"])
        action.axes = [float(v) for v in logits]
        action.buttons = [int(np.argmax(logits))]
        if not try_publish(self, self._action_pub, action, self.counts):
            return
        self.counts["actions"] += 1
        self.latency_ms.append(1000 * (time.perf_counter() - start))

    def _publish_diagnostics(self) -> None:
        state = self.state
        values = {"state": state, "head": str(self.get_parameter("head").value),
                  "backend": str(self.get_parameter("backend").value),
                  "readout": getattr(self.policy, "readout", "exact") if self.policy is not None else "none loaded",
                  **{k: str(self.get_parameter(k).value) for k in ("shots", "noise", "device_model")},
                  **{k: str(v) for k, v in self.counts.items()},
                  **{f"malformed_{k}": str(v) for k, v in self.malformed_kinds.items()}}
        if self.input == "frames":
            values.update({f"stack_restarts_{k}": str(v) for k, v in self.restarts.items()})
        if self.latency_ms:
            lat = np.array(self.latency_ms)
            values.update(latency_p50_ms=f"{np.percentile(lat, 50):.3f}", latency_p99_ms=f"{np.percentile(lat, 99):.3f}")
        level, message = DiagnosticStatus.OK, "serving"
        if self.counts["nonfinite_logits"] or self.counts["publish_failed"]:
            level = DiagnosticStatus.WARN
            message = (f"serving; {self.counts['nonfinite_logits']} frames with non-finite logits and "
                       f"{self.counts['publish_failed']} failed publishes got no action")
        if state != "active":
            level, message = DiagnosticStatus.OK, (
                f"inactive: head {values['head']} loaded, not answering ({self.counts['ignored']} frames ignored); "
                "activate to serve" if state == "inactive" else
                f"finalized: shut down, exiting ({self.counts['ignored']} frames ignored)" if state == "finalized" else
                f"{state}: not answering ({self.counts['ignored']} frames ignored); configure and activate to serve")
        if self.problem:
            level, message = DiagnosticStatus.ERROR, self.problem
        publish_status(self, self._diag_pub, "vkd/head_node", level, message, values)


def _reason(error: Exception) -> str:
    """One line saying why a configuration was refused (a foreign exception names its type)."""
    if isinstance(error, (Unconfigured, VkdError)):
        return one_line(error)
    return f"the checkpoint does not load ({type(error).__name__}: {' '.join(str(error).split())[:300]})"


def main(args: list[str] | None = None) -> int:
    return run_node("head_node", HeadNode, args)


if __name__ == "__main__":
    sys.exit(main())
