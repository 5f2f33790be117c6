"""Spinning a node until it is done or the process is asked to stop (SIGINT/SIGTERM).

rclpy turns SIGINT and SIGTERM into a context shutdown: ``spin`` then raises
``ExternalShutdownException``, and a callback caught half-way (a publish on the now invalid
context) raises an ``RCLError``. Both mean "stop" here, so every vkd node shuts down cleanly,
with exit code 0 and no traceback, and runs its own clean-up.
"""
from __future__ import annotations

import os
import signal
import threading
from typing import Callable

import rclpy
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
