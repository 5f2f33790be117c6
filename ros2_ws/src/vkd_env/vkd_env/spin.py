"""Spinning a node until it is done or the process is asked to stop (SIGINT/SIGTERM).

rclpy turns SIGINT and SIGTERM into a context shutdown: ``spin`` then raises
``ExternalShutdownException``, and a callback caught half-way (a publish on the now invalid
context) raises an ``RCLError``. Both mean "stop" here, so every vkd node shuts down cleanly,
with exit code 0 and no traceback, and runs its own clean-up.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import time
from typing import Callable

import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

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


def init_with_stop_flag(args: list[str] | None = None) -> threading.Event:
    """``rclpy.init`` for a node that must never be interrupted half-way (the recorder writing a bag).

    rclpy's own SIGINT handling also raises ``KeyboardInterrupt`` wherever the main thread happens
    to be, for example inside a chunk being written, and a clean-up that then writes the same block
    again would duplicate it. Here rclpy installs no handlers; SIGINT and SIGTERM only set the
    returned flag, and the node's spin loop stops at the next callback boundary (≤ 0.1 s). Repeated
    signals are harmless; call ``ignore_stop_signals`` once the clean-up is done, or a signal landing
    while Python shuts down (it restores the default handlers then) would still kill the process.
    """
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()

    def request_stop(_signum, _frame) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, request_stop)
    return stop


def ignore_stop_signals() -> None:
    """SIGINT and SIGTERM are ignored from now on (the process is about to exit with its own code)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)


def publish_status(node, publisher, name: str, level: bytes, message: str, values: dict[str, str]) -> None:
    """Publish one ``DiagnosticStatus`` (hardware ``vkd``) on ``/diagnostics``, stamped now."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    status = DiagnosticStatus(level=level, name=name, message=message, hardware_id="vkd",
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
    """A node's ``main``: init with a stop flag, ``make()`` the node (a ``VkdError``, e.g. a bad
    parameter, prints one line ``<name>: error: ...`` and returns 2), ``serve(node, stop)`` (default:
    spin until SIGINT/SIGTERM), then ``finish(node, stop)`` (default: ``node.close()`` if it has one),
    destroy and shut down. Returns ``finish``'s exit code (default 0). SIGINT/SIGTERM only set ``stop``:
    rclpy's own handlers would shut the context down under a running callback, whose publish then
    fails with a FATAL line."""
    from vkd_env.errors import VkdError

    stop = init_with_stop_flag(args)
    try:
        node = make()
    except VkdError as error:
        print(f"{name}: error: {one_line(error)}", file=sys.stderr)
        rclpy.try_shutdown()
        ignore_stop_signals()
        return 2
    code = 0
    try:
        if serve is None:
            spin_until(node, stop.is_set)
        else:
            serve(node, stop)
    finally:
        if finish is not None:
            code = finish(node, stop)
        elif callable(getattr(node, "close", None)):
            node.close()
        node.destroy_node()
        rclpy.try_shutdown()
        ignore_stop_signals()
    return code


def serve_until_done(node, stop: threading.Event) -> None:
    """For a node with ``done`` and ``linger(stop)``: spin until done or stopped; when done, linger."""
    spin_until(node, lambda: node.done or stop.is_set())
    if node.done and not stop.is_set():
        node.linger(stop)


def linger(node, publishers, stop: threading.Event, spin_s: float, ack_s: float = 5.0) -> None:
    """After a node's last message: spin ``spin_s`` for late subscribers (unless ``stop`` is set), then
    wait (at most ``ack_s`` each) until every reliable subscriber of ``publishers`` has acknowledged."""
    end = time.monotonic() + spin_s
    if spin_until(node, lambda: time.monotonic() > end or stop.is_set(), period=0.05) or stop.is_set():
        return
    for pub in publishers:
        if not pub.wait_for_all_acked(Duration(seconds=ack_s)):
            node.get_logger().warning(f"leaving with unacknowledged messages on {pub.topic_name} after {ack_s:g} s")
