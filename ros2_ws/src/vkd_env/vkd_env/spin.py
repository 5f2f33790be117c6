"""Spinning a node until it is done or the process is asked to stop (SIGINT/SIGTERM).

rclpy turns SIGINT and SIGTERM into a context shutdown: ``spin`` then raises
``ExternalShutdownException``, and a callback caught half-way (a publish on the now invalid
context) raises an ``RCLError``. Both mean "stop" here, so every vkd node shuts down cleanly,
with exit code 0 and no traceback, and runs its own clean-up.

A clean-up that hangs is not waited on for ever: ``STOP_GRACE_S`` after the stop, every thread's Python
stack goes to stderr, and a node with nothing of its own to save (no ``finish``: head_node, env_node,
camera_node) exits with code 1 (its Fast DDS shared-memory segment is then left behind, as after a kill);
the recorder and the player are never cut short. ``kill -USR1 PID`` writes every thread's stack of any
vkd node at any time, even one whose main thread is stuck in C.
"""
from __future__ import annotations

import difflib
import faulthandler
import os
import re
import signal
import sys
import threading
import time
from typing import Callable

import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn

# ``rclpy.spin_once(node)`` adds the node to an executor and removes it again on every call, which
# rebuilds the wait set each time; a lockstep loop calls it twice per step. Each node gets one
# executor for its life instead: rclpy's EventsExecutor (C++, event queue, no wait-set rebuild;
# `vkd bench loop`, angle head, paired runs: 489 vs 435 and 393 vs 369 steps/s against the
# SingleThreadedExecutor). It is marked experimental in rclpy: VKD_EXECUTOR=single switches back.
EXECUTORS = ("events", "single")


def node_executor(node):
    """The executor that spins ``node`` (made once, the node added once)."""
    executor = getattr(node, "_vkd_executor", None)
    if executor is None:
        kind = os.environ.get("VKD_EXECUTOR", "events")
        if kind not in EXECUTORS:
            raise ValueError(f"VKD_EXECUTOR={kind!r}: expected one of {', '.join(EXECUTORS)}")
        if kind == "events":
            from rclpy.experimental import EventsExecutor

            executor = EventsExecutor(context=node.context)
        else:
            executor = SingleThreadedExecutor(context=node.context)
        executor.add_node(node)
        node._vkd_executor = executor
    return executor


def spin_until(node, done: Callable[[], bool] = lambda: False, period: float = 0.1) -> bool:
    """Spin ``node`` until ``done()`` or shutdown; returns True if it ended by shutdown."""
    executor = node_executor(node)
    try:
        while node.context.ok() and not done():
            executor.spin_once(timeout_sec=period)
    except (KeyboardInterrupt, ExternalShutdownException):
        return True
    except Exception:  # noqa: BLE001 - only swallowed when the context is already shut down
        if node.context.ok():
            raise
        return True
    return not node.context.ok()


class StopFlag:
    """A stop request that a signal handler may set: one attribute store, no lock.

    ``threading.Event.set`` takes the Event's lock; Python runs signal handlers on the main thread between two
    bytecodes, so a second signal landing while the first handler is inside ``set`` (a Ctrl-C burst, or a
    terminal's signal to the group followed by ``ros2 run`` forwarding it) runs the handler again inside it,
    and the second ``set`` waits for ever on the lock the first one holds: the main thread deadlocks with no
    line logged (seen: head_node under a frame flood, stacks taken with py-spy). Same interface as the Event's
    ``set``/``is_set``, and ``wait`` polls."""

    __slots__ = ("_set",)

    def __init__(self) -> None:
        self._set = False

    def set(self) -> None:
        self._set = True

    def is_set(self) -> bool:
        return self._set

    def wait(self, timeout: float | None = None) -> bool:
        end = None if timeout is None else time.monotonic() + timeout
        while not self._set and (end is None or time.monotonic() < end):
            time.sleep(0.01)
        return self._set


def init_with_stop_flag(args: list[str] | None = None, exit_on_hang: bool = False) -> StopFlag:
    """``rclpy.init`` for a node that must never be interrupted half-way (the recorder writing a bag).

    rclpy's own SIGINT handling also raises ``KeyboardInterrupt`` wherever the main thread happens
    to be, for example inside a chunk being written, and a clean-up that then writes the same block
    again would duplicate it. Here rclpy installs no handlers; SIGINT and SIGTERM only set the
    returned flag, and the node's spin loop stops at the next callback boundary (≤ 0.1 s). Repeated
    signals are harmless; call ``ignore_stop_signals`` once the clean-up is done, or a signal landing
    while Python shuts down (it restores the default handlers then) would still kill the process.
    ``exit_on_hang``: whether a clean-up still running ``STOP_GRACE_S`` after the stop ends the process
    (exit 1) after writing every stack; False (the default, for a node with data to save) only writes them.
    """
    from rclpy.signals import SignalHandlerOptions

    from vkd_env.dds import use_vkd_profile

    use_vkd_profile()  # before the process's first participant: Fast DDS reads its profile once
    _init_rcl(lambda: rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO))
    stop = StopFlag()

    def request_stop(_signum, _frame) -> None:  # runs again inside itself on a second signal: no locks here
        stop.set()

    _WATCH["exit"] = bool(exit_on_hang)
    _watch_stop_signals(stop)  # first: a signal from now on reaches the watcher
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, request_stop)
    return stop


#: Seconds a node may take, after SIGINT/SIGTERM, to finish its clean-up and exit. Past them every
#: thread's Python stack is written to stderr (faulthandler's own thread, which needs neither the GIL nor
#: the main thread), and a node with nothing of its own to save exits with code 1 instead of hanging.
#: Shorter than the 15 s a ``vkd launch`` waits before it kills a node, so the stacks are not lost.
STOP_GRACE_S = 8.0
_WATCH: dict = {"exit": False}


def arm_stop_grace() -> None:
    """Start (or restart) the grace timer: ``STOP_GRACE_S`` from now, every stack, and exit 1 if so set."""
    faulthandler.dump_traceback_later(STOP_GRACE_S, exit=_WATCH["exit"], file=sys.stderr)


def _watch_stop_signals(stop: StopFlag) -> None:
    """Set ``stop`` from a thread of its own as soon as SIGINT/SIGTERM arrives, and arm the grace timer;
    ``kill -USR1`` dumps every stack at once (faulthandler's C handler).

    Python runs a signal handler on the main thread between two bytecodes, so a main thread blocked in C
    (an executor's wait, a DDS call) would not even see the stop. The C-level handler also writes the
    signal's number to the wakeup fd at once; this thread reads it. (A main thread stuck in C while it
    holds the GIL keeps this thread from running too; ``run_node`` arms the timer again from the main
    thread when spinning ends, and SIGUSR1 needs no GIL.)"""
    faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)

    def watch() -> None:
        while True:
            try:
                data = os.read(read_fd, 64)
            except OSError:
                return
            if not data:
                return
            if signal.SIGINT in data or signal.SIGTERM in data:
                stop.set()
                arm_stop_grace()
                return

    threading.Thread(target=watch, name="vkd-stop-watch", daemon=True).start()


def ignore_stop_signals() -> None:
    """SIGINT and SIGTERM are ignored from now on (the process is about to exit with its own code)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    faulthandler.cancel_dump_traceback_later()


def release_executor(node) -> None:
    """Detach ``node`` from its executor before the node is destroyed: the executor clears the callbacks it
    set on the node's subscriptions (the EventsExecutor registers one per subscription with the DDS
    reader), so no incoming message reaches a subscription being torn down."""
    executor = getattr(node, "_vkd_executor", None)
    if executor is not None:
        node._vkd_executor = None
        try:
            executor.shutdown(timeout_sec=STOP_GRACE_S)
        except Exception:  # noqa: BLE001 - the context may already be shut down; nothing is left to clear
            pass


#: How to remap, for a bad ``-r`` rule or a node its remapped names cannot create.
REMAP_FIX = ("remap with -r __ns:=/robot1 (a namespace: /name/name), -r __node:=name, -r vkd/action:=other/name "
             "(names of letters, digits and _, not starting with a digit)")
#: What a params file looks like, for every way one does not read.
PARAMS_FILE_FIX = "a params file is YAML: <node name or /**>:, then ros__parameters:, then name: value lines"


def status_name(namespace: str, name: str) -> str:
    """The ``/diagnostics`` status name of ``name`` published by a node in ``namespace``."""
    namespace = namespace.strip("/")
    return f"{namespace}/{name}" if namespace else name


def publish_status(node, publisher, name: str, level: bytes, message: str, values: dict[str, str]) -> None:
    """Publish one ``DiagnosticStatus`` on ``/diagnostics``, stamped now.

    ``/diagnostics`` is one topic for the whole system, so a node in a namespace prefixes the status
    name with it (``vkd/head_node`` in the root namespace, ``robot1/vkd/head_node`` under ``/robot1``);
    ``hardware_id`` is the node's fully qualified name."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    name = status_name(node.get_namespace(), name)
    status = DiagnosticStatus(level=level, name=name, message=message, hardware_id=node.get_fully_qualified_name(),
                              values=[KeyValue(key=k, value=v) for k, v in values.items()])
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = node.get_clock().now().to_msg()
    publisher.publish(msg)


# ------------------------------------------------------------------------- parameters
def _num(x) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


def _kind(default) -> str:
    return {bool: "bool", int: "integer", float: "number", str: "string"}[type(default)]


def param_problem(name: str, value, default, choices=None, low=None, high=None) -> str | None:
    """Why ``value`` is not a valid value of parameter ``name`` (None if it is)."""
    import math

    kind = _kind(default)
    if kind == "number" and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if type(value) is not type(default):
        article = "an" if kind == "integer" else "a"
        return f"parameter {name}={value!r} has type {type(value).__name__}, expected {article} {kind}"
    if choices is not None and value not in choices:
        return f"parameter {name}={value!r} is not one of {', '.join(map(str, choices))}"
    if kind == "number" and not math.isfinite(value):
        return f"parameter {name}={value!r} must be a finite number"
    if (low is not None and value < low) or (high is not None and value > high):
        return f"parameter {name}={value!r} is out of range [{_num(low)}, {_num(high)}]"
    return None


def declare_checked(node, name: str, default, description: str, *, choices=None, low=None, high=None,
                    read_only: bool = False):
    """Declare a parameter with its type, description and range (ROS convention), and return its value.

    An integer given for a number parameter (``-p resend_s:=2``) is taken as that number. Any other
    bad value raises :class:`VkdError` naming the parameter, the value and what it accepts, so a
    node's ``main`` can print one line and exit with code 2 (never a traceback).
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
    from rclpy.exceptions import ParameterException
    from rclpy.parameter import Parameter

    from vkd_env.errors import VkdError

    kind = _kind(default)
    types = {"bool": ParameterType.PARAMETER_BOOL, "integer": ParameterType.PARAMETER_INTEGER,
             "number": ParameterType.PARAMETER_DOUBLE, "string": ParameterType.PARAMETER_STRING}
    constraints = ""
    extra = {}
    if choices is not None:
        constraints = f"one of {'|'.join(map(str, choices))}"
    elif kind == "integer" and low is not None:
        extra["integer_range"] = [IntegerRange(from_value=int(low), to_value=int(high), step=1)]
        constraints = f"an integer in [{int(low)}, {int(high)}]"
    elif kind == "number" and low is not None:
        extra["floating_point_range"] = [FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]
        constraints = f"a finite number in [{_num(low)}, {_num(high)}]"
    descriptor = ParameterDescriptor(name=name, type=types[kind], description=description,
                                     additional_constraints=constraints, read_only=read_only, **extra)
    overrides = getattr(node, "_parameter_overrides", {})
    given = overrides.get(name)
    if kind == "number" and given is not None and given.type_ == Parameter.Type.INTEGER:
        overrides[name] = Parameter(name, Parameter.Type.DOUBLE, float(given.value))
        given = overrides[name]
    fix = f"pass -p {name}:=VALUE, {constraints or ('an ' if kind == 'integer' else 'a ') + kind} (default {default!r})"
    if given is not None:
        problem = param_problem(name, given.value, default, choices, low, high)
        if problem:
            origin = parameter_origin(node, name)
            if origin != "-p":
                problem += f" (from {origin})"
                fix = f"set {name} to {constraints or ('an ' if kind == 'integer' else 'a ') + kind} (default {default!r})"
            raise VkdError(problem, fix)
    try:
        value = node.declare_parameter(name, default, descriptor).value
    except ParameterException as error:
        raise VkdError(f"parameter {name}: {str(error).splitlines()[0]}", fix) from None
    problem = param_problem(name, value, default, choices, low, high)
    if problem:
        raise VkdError(problem, fix)
    return value


def one_line(error) -> str:
    """A VkdError (or any exception) as one line: problem, then the fix."""
    problem = getattr(error, "problem", None) or str(error)
    fix = getattr(error, "fix", None)
    text = f"{problem}; fix: {fix}" if fix else problem
    return " ".join(str(text).split())


def try_publish(node, publisher, msg, counts: dict, key: str = "publish_failed") -> bool:
    """Publish ``msg``; back-pressure (a KEEP_ALL writer whose history is full because a reliable reader
    stopped acknowledging: ``publish`` raises RCLError) is counted in ``counts[key]``, logged on the
    first and every 1000th time, and survived. Returns whether the message went out."""
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    try:
        publisher.publish(msg)
        return True
    except _rclpy.RCLError as error:
        if not node.context.ok():
            raise  # shutting down: spin_until treats it as the stop it is
        counts[key] = counts.get(key, 0) + 1
        if counts[key] == 1 or counts[key] % 1000 == 0:
            node.get_logger().warning(
                f"publish on {publisher.topic_name} failed ({counts[key]} so far: "
                f"{' '.join(str(error).split())[:200]}); a reliable subscriber is not reading (stalled?); "
                "the message is dropped and the node keeps serving")
        return False


def run_node(name: str, make: Callable, args: list[str] | None = None, serve: Callable | None = None,
             finish: Callable | None = None) -> int:
    """A node's ``main``: check its ``--params-file`` files, init with a stop flag, ``make()`` the node (a
    ``VkdError``, e.g. a bad parameter or a params file that does not parse, prints one line
    ``<name>: error: ...`` and returns 2), ``serve(node, stop)`` (default: spin until SIGINT/SIGTERM, or
    until a managed node is shut down), then ``finish(node, stop)`` (default: ``node.close()`` if it has
    one), destroy and shut down. Returns ``finish``'s exit code (default 0). SIGINT/SIGTERM only set
    ``stop``: rclpy's own handlers would shut the context down under a running callback, whose publish
    then fails with a FATAL line. A managed node (:class:`ManagedNode`) still up when spinning ends goes
    through its ``shutdown`` transition first. A clean-up still running ``STOP_GRACE_S`` after a stop signal
    writes every thread's stack to stderr and, without a ``finish``, exits 1 (module docstring)."""
    from vkd_env.errors import VkdError

    try:
        load_params_files(sys.argv if args is None else args)
        # a node with a clean-up of its own (a bag to close) is never cut short
        stop = init_with_stop_flag(args, exit_on_hang=finish is None)
    except VkdError as error:
        print(f"{name}: error: {one_line(error)}", file=sys.stderr)
        ignore_stop_signals()
        return 2
    from rclpy.exceptions import NameValidationException
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    node = None
    try:
        try:
            node = make()
        except (NameValidationException, _rclpy.RCLError) as error:  # e.g. -r __ns:=/a/ or -r __node:=1x
            raise VkdError(f"the node cannot be created with these ROS arguments: {_rcl_reason(error)}",
                           REMAP_FIX) from None
        check_parameter_names(node)  # for a node that does not check right after declaring (once only)
    except VkdError as error:
        print(f"{name}: error: {one_line(error)}", file=sys.stderr)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        ignore_stop_signals()
        return 2
    from vkd_env import dds

    node.get_logger().debug(f"DDS: {dds.applied}")
    code = 0
    try:
        if serve is None:
            spin_until(node, lambda: stop.is_set() or finalized(node))
        else:
            serve(node, stop)
        if finalized(node) and not stop.is_set():  # shut down by a `change_state` call: its answer was just
            end = time.monotonic() + 0.5  # handed to DDS; a node destroyed at once can drop it unsent
            spin_until(node, lambda: stop.is_set() or time.monotonic() > end, period=0.05)
    finally:
        if stop.is_set():
            arm_stop_grace()  # from the main thread too, which surely holds the GIL here
        if isinstance(node, ManagedNode):
            node.shut_down_if_up()
        if finish is not None:
            code = finish(node, stop)
        elif callable(getattr(node, "close", None)):
            node.close()
        release_executor(node)
        node.destroy_node()
        rclpy.try_shutdown()
        ignore_stop_signals()
    return code


def serve_until_done(node, stop: StopFlag) -> None:
    """For a node with ``done`` and ``linger(stop)``: spin until done or stopped; when done, linger."""
    spin_until(node, lambda: node.done or stop.is_set() or finalized(node))
    if node.done and not stop.is_set() and not finalized(node):
        node.linger(stop)


def linger(node, publishers, stop: StopFlag, spin_s: float, ack_s: float = 5.0) -> None:
    """After a node's last message: spin ``spin_s`` for late subscribers (unless ``stop`` is set), then
    wait (at most ``ack_s`` each) until every reliable subscriber of ``publishers`` has acknowledged."""
    end = time.monotonic() + spin_s
    if spin_until(node, lambda: time.monotonic() > end or stop.is_set(), period=0.05) or stop.is_set():
        return
    for pub in publishers:
        if not pub.wait_for_all_acked(Duration(seconds=ack_s)):
            node.get_logger().warning(f"leaving with unacknowledged messages on {pub.topic_name} after {ack_s:g} s")


# ------------------------------------------------------------------------- params files
#: The ``--params-file`` files of this process, as :func:`load_params_files` read them: (path, sections),
#: sections = {node pattern (``head_node``, ``/ns/head_node``, ``/**``): {parameter: line}}.
PARAMS_FILES: list[tuple[str, dict[str, dict[str, int]]]] = []
_RCL_PARAMS_ERROR = re.compile(r"params file: '--params-file (?P<file>.*?)'\. Error: (?P<why>.*?)(?:, at /|$)", re.S)


def params_file_args(argv: list[str]) -> list[str]:
    """The files named by ``--params-file FILE`` inside the ``--ros-args`` sections of ``argv``."""
    files, inside, it = [], False, iter(argv)
    for arg in it:
        if arg == "--ros-args":
            inside = True
        elif arg == "--":
            inside = False
        elif inside and arg == "--params-file":
            files.append(next(it, ""))
    return files


def read_params_file(path: str) -> dict[str, dict[str, int]]:
    """The sections of a ROS 2 params file (``<node>: ros__parameters: {name: value}``), each parameter
    with its line; a file that cannot be read, is not YAML or is not laid out as rcl reads it raises
    :class:`VkdError` naming the file and the line."""
    import yaml

    from vkd_env.errors import VkdError

    fix = PARAMS_FILE_FIX
    try:
        text = open(path, encoding="utf-8").read()
    except (OSError, UnicodeDecodeError) as error:
        raise VkdError(f"params file {path} cannot be read ({getattr(error, 'strerror', None) or error})",
                       "pass --params-file FILE, an existing YAML file") from None
    try:
        root = yaml.compose(text)
    except yaml.MarkedYAMLError as error:
        mark = error.problem_mark or error.context_mark
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise VkdError(f"params file {path}{where}: not valid YAML ({error.problem or error.context})", fix) from None
    except yaml.YAMLError as error:
        raise VkdError(f"params file {path}: not valid YAML ({' '.join(str(error).split())})", fix) from None
    sections: dict[str, dict[str, int]] = {}

    def bad(node, what: str):
        return VkdError(f"params file {path} line {node.start_mark.line + 1}: {what}", fix)

    def parameters(mapping, prefix: str, into: dict[str, int]) -> None:
        for key, value in mapping.value:
            name = prefix + str(key.value)
            if name in into:
                raise bad(key, f"parameter {name} is set twice (also line {into[name]}): keep one")
            if isinstance(value, yaml.MappingNode) and not value.value:
                raise bad(value, f"parameter {name}: an empty mapping is not a value (write {name}: VALUE)")
            if isinstance(value, yaml.MappingNode):
                parameters(value, name + ".", into)
            elif isinstance(value, yaml.SequenceNode) and any(not isinstance(v, yaml.ScalarNode) for v in value.value):
                raise bad(value, f"parameter {name}: a list holds plain values only")
            else:
                into[name] = key.start_mark.line + 1

    def walk(node, keys: list[str]) -> None:
        if not isinstance(node, yaml.MappingNode):
            if not keys:
                raise bad(node, "expected a mapping: <node name or /**>:, then ros__parameters:")
            above = "/".join(keys[:-1]) or "NODE"
            raise bad(node, f"{keys[-1]} is outside ros__parameters (write {above}:, then ros__parameters:, "
                            f"then {keys[-1]}: ...)")
        for key, value in node.value:
            if key.value == "ros__parameters":
                if not keys:
                    raise bad(key, "ros__parameters needs a node name (or /**) above it")
                if not isinstance(value, yaml.MappingNode):
                    raise bad(value, "ros__parameters must hold name: value lines")
                parameters(value, "", sections.setdefault("/".join(keys), {}))
            else:
                walk(value, [*keys, str(key.value)])

    if root is not None:
        walk(root, [])
    return sections


def load_params_files(argv: list[str]) -> None:
    """Read every ``--params-file`` of ``argv`` into :data:`PARAMS_FILES` (rcl applies them; this names
    the file and line of a mistake, and lets :func:`check_parameter_names` say where a name came from)."""
    PARAMS_FILES.clear()
    for path in params_file_args(argv):
        PARAMS_FILES.append((path, read_params_file(path)))


def _init_rcl(init: Callable[[], None]) -> None:
    """``init()`` (``rclpy.init``) with rcl's own complaint about a params file turned into a VkdError:
    what rcl writes to stderr on the way is held back then, so the node's error is its one line."""
    import tempfile

    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    from vkd_env.errors import VkdError

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        failure = None
        try:
            init()
        except (_rclpy.RCLError, _rclpy.UnknownROSArgsError) as error:
            failure = error
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        held.seek(0)
        written = held.read()
    match = _RCL_PARAMS_ERROR.search(str(failure)) if failure is not None else None
    if match is None:
        if isinstance(failure, _rclpy.UnknownROSArgsError):
            raise VkdError(f"unknown ROS arguments {failure}",
                           "after --ros-args pass -p name:=value, -r from:=to, --params-file FILE (quote values "
                           "with spaces)")
        if failure is not None and "remap rule" in str(failure):  # a bad -r (namespace, node name, topic)
            raise VkdError(f"the ROS arguments do not parse: {_rcl_reason(failure)}",
                           REMAP_FIX)
        os.write(2, written)
        if failure is not None:
            raise failure
        return
    raise VkdError(f"params file {match['file']}: {' '.join(match['why'].split())} (rcl could not read it)",
                   PARAMS_FILE_FIX)


def _rcl_reason(error: Exception) -> str:
    """rcl's complaint in one line, without its source locations (``, at ./src/...``)."""
    text = " ".join(str(error).split())
    return re.sub(r",? at \S+:\d+", "", text)[:300]


def _wildcard(pattern: str) -> bool:
    return "*" in pattern


def _matches(pattern: str, fqn: str) -> bool:
    """Whether a params-file section ``pattern`` names node ``fqn`` (rcl's wildcards: ``**`` any number
    of name tokens, ``*`` within one)."""
    from fnmatch import fnmatchcase

    def match(pat: list[str], name: list[str]) -> bool:
        if not pat:
            return not name
        if pat[0] == "**":
            return any(match(pat[1:], name[k:]) for k in range(len(name) + 1))
        return bool(name) and fnmatchcase(name[0], pat[0]) and match(pat[1:], name[1:])

    return match(pattern.strip("/").split("/"), fqn.strip("/").split("/"))


def parameter_origin(node, name: str) -> str:
    """Where parameter ``name`` of ``node`` was given: ``params file F line N`` (this node's own
    section first), or ``-p`` when no params file of this node sets it."""
    fqn = node.get_fully_qualified_name()
    found = [(_wildcard(key), path, params[name]) for path, sections in PARAMS_FILES
             for key, params in sections.items() if name in params and _matches(key, fqn)]
    if not found:
        return "-p"
    wild, path, line = sorted(found)[0]
    return f"params file {path} line {line}"


def check_parameter_names(node) -> None:
    """Refuse (:class:`VkdError`) a parameter given to ``node`` (``-p`` or its own section of a params
    file) that it does not declare, naming it and where it came from; one that only a wildcard section
    (``/**``) sets, as a file shared by several nodes does, is a warning. Call after every declaration."""
    from vkd_env.errors import VkdError

    if getattr(node, "_vkd_names_checked", False):
        return
    node._vkd_names_checked = True
    fqn = node.get_fully_qualified_name()
    for path, sections in PARAMS_FILES:
        if sections and not any(_matches(key, fqn) for key in sections):
            node.get_logger().warning(f"params file {path} sets nothing for {fqn}: its sections are "
                                      f"{', '.join(sections)} (a section is the node's name, or /** for every node)")
    declared = set(node._parameters)
    unknown = sorted(set(node._parameter_overrides) - declared)
    if not unknown:
        return
    refused, warned = [], []
    for name in unknown:
        sections = [(key, path, params[name]) for path, sections in PARAMS_FILES
                    for key, params in sections.items() if name in params and _matches(key, fqn)]
        own = [s for s in sections if not _wildcard(s[0])]
        if sections and not own:
            warned.append(f"{name} ({sections[0][1]} line {sections[0][2]}, section {sections[0][0]})")
        else:
            where = f"params file {own[0][1]} line {own[0][2]}" if own else "-p"
            close = difflib.get_close_matches(name, sorted(declared), n=1)
            refused.append(f"{name} ({where}{f'; did you mean {close[0]}?' if close else ''})")
    ours = ", ".join(sorted(declared - {"use_sim_time", "start_type_description_service"}))
    if warned:
        node.get_logger().warning(f"ignored: {', '.join(warned)}: {node.get_name()} has no such parameter "
                                  f"(a wildcard section of a params file sets it; {node.get_name()}'s are {ours})")
    if refused:
        raise VkdError(f"unknown parameter{'s' if len(refused) > 1 else ''} {', '.join(refused)}: "
                       f"{node.get_name()} has no such parameter", f"its parameters are {ours} (docs/topics.md)")


# ------------------------------------------------------------------------- managed (lifecycle) nodes
def finalized(node) -> bool:
    """Whether ``node`` is a managed node that went through its ``shutdown`` transition."""
    return isinstance(node, ManagedNode) and node.state == "finalized"


class ManagedNode(LifecycleNode):
    """A vkd node with the ROS 2 lifecycle (rclpy's ``LifecycleNode``: ``~/get_state``,
    ``~/change_state``, ``~/get_available_transitions``, ``~/transition_event``).

    On top of rclpy: a transition not allowed from the current state is refused with a warning naming
    the state and the transitions it allows (rclpy would raise inside the service callback, which
    kills the node); every transition is logged; :meth:`begin` walks configure -> activate when the
    ``autostart`` parameter is true; a transition callback that raises is logged and fails the
    transition instead of being swallowed.
    """

    def __init__(self, node_name: str, **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        self.autostart_pending = False  # autostart asked for and no one has driven the lifecycle since
        self.last_refusal = ""
        service = self._service_change_state
        self._rclpy_change_state = service.callback
        service.callback = self._on_change_state

    @property
    def state(self) -> str:
        """The current lifecycle state's label (``unconfigured``, ``inactive``, ``active``, ``finalized``...)."""
        return self._state_machine.current_state[1]

    def allowed(self) -> dict[str, int]:
        """The transitions allowed from the current state, by label."""
        return {label: tid for tid, label, *_ in self._state_machine.available_transitions}

    def _on_change_state(self, request, response):
        allowed = self.allowed()
        label = request.transition.label or next((k for k, v in allowed.items() if v == request.transition.id), "")
        if label not in allowed:
            asked = request.transition.label or f"id {request.transition.id}"
            self.last_refusal = (f"transition {asked} refused: not allowed from state {self.state} "
                                 f"(allowed: {', '.join(allowed) or 'none'})")
            self.get_logger().warning(self.last_refusal)
            response.success = False
            return response
        self.autostart_pending = False  # someone drives the lifecycle: parameter sets no longer walk it up
        return self._rclpy_change_state(request, response)

    def transition(self, label: str) -> bool:
        """Trigger transition ``label`` from here (logged); True if it succeeded."""
        trigger = {"configure": self.trigger_configure, "activate": self.trigger_activate,
                   "deactivate": self.trigger_deactivate, "cleanup": self.trigger_cleanup,
                   "shutdown": self.trigger_shutdown}[label]
        return trigger() == TransitionCallbackReturn.SUCCESS

    def begin(self, autostart: bool) -> None:
        """With ``autostart``: configure, then activate if that worked (a failed configure stays
        ``unconfigured`` with its reason, and :attr:`autostart_pending` lets the node try again)."""
        self.autostart_pending = bool(autostart)
        if not autostart:
            self.get_logger().info("autostart is false: unconfigured until configured and activated "
                                   f"({self.get_fully_qualified_name()}/change_state)")
            return
        self.walk_up()

    def walk_up(self) -> bool:
        """configure (if unconfigured) -> activate (if inactive); True once active."""
        if self.state == "unconfigured" and not self.transition("configure"):
            return False
        if self.state == "inactive" and not self.transition("activate"):
            return False
        self.autostart_pending = False
        return self.state == "active"

    def shut_down_if_up(self) -> None:
        """The ``shutdown`` transition unless already finalized (the process is stopping)."""
        if self.state != "finalized" and self.context.ok():
            try:
                self.trigger_shutdown()
            except Exception as error:  # noqa: BLE001 - stopping anyway; say why the transition failed
                self.get_logger().warning(f"shutdown transition failed: {one_line(error)}")

    #: The state each transition leads to when its callback succeeds.
    GOALS = {"configure": "inactive", "activate": "active", "deactivate": "inactive", "cleanup": "unconfigured",
             "shutdown": "finalized", "error processing": "unconfigured"}

    def guarded(self, label: str, previous, work: Callable[[], str | None]):
        """Run transition ``label``'s ``work`` (returns None on success or the reason it failed) from state
        ``previous`` (what rclpy hands a transition callback) and log the outcome; an exception is logged
        and fails the transition."""
        before = getattr(previous, "label", str(previous))
        try:
            reason = work()
        except Exception as error:  # noqa: BLE001 - rclpy would swallow it silently
            reason = f"{type(error).__name__}: {' '.join(str(error).split())[:300]}"
        if reason:
            self.get_logger().error(f"{label} failed, staying {before}: {reason.removeprefix(before + ': ')}")
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info(f"lifecycle: {label}: {before} -> {self.GOALS[label]}")
        return TransitionCallbackReturn.SUCCESS
