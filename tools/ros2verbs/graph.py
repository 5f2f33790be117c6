"""What the verbs share: one hidden rclpy node per call, discovery, names, QoS, types, Ctrl-C.

There is no ros2 daemon here, so every call discovers the graph itself: :meth:`Session.settle`
spins until what the verb asks about is known and the graph has stopped changing (``--spin-time``
bounds the wait). Ctrl-C and SIGTERM only set a flag that every wait checks (rclpy's own signal
handlers are off), so a verb stops between two spins and exits 130 (143) without a traceback.
"""
from __future__ import annotations

import importlib
import os
import signal
import time

_SIGNAL = {"number": None}
HIDDEN_PREFIX = "_"
# How long a call listens to discovery. ros2cli without its daemon listens 0.5 s; with Fast DDS here a node
# that has been running for a while is often discovered only at its next participant announcement (every
# 3 s): its answer to this process's first announcement tends to come before this participant can take it.
# A call that looks for one thing (a node, a topic's type, a service) stops as soon as it is found and the
# graph is quiet; a list or a count (``node list``, ``topic info`` ...) listens the whole time, as there is
# no telling when it is complete.
DEFAULT_SPIN_TIME = 3.5
QUIET_S = 0.4  # what was looked for is taken as fully discovered once the graph has not changed this long


class CliError(Exception):
    """A user mistake or an unmet condition: printed as one line on stderr, exit status ``code``."""

    def __init__(self, message: str, code: int = 1) -> None:
        super().__init__(message)
        self.code = code


class Interrupted(Exception):
    """Ctrl-C (SIGINT) or SIGTERM arrived: the verb stops cleanly, exit 128 + signal."""

    @property
    def code(self) -> int:
        return 128 + (_SIGNAL["number"] or signal.SIGINT)


def install_signal_handlers() -> None:
    def stop(signum, _frame):  # one store, no lock: a second signal may run this again inside itself
        _SIGNAL["number"] = signum

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)


def check_stop() -> None:
    if _SIGNAL["number"] is not None:
        raise Interrupted()


def absolute_node_name(name: str) -> str:
    return name if name.startswith("/") else "/" + name


def split_node_name(full_name: str) -> tuple[str, str]:
    namespace, _, base = full_name.rpartition("/")
    return base, namespace or "/"


def is_hidden(name: str) -> bool:
    return any(part.startswith(HIDDEN_PREFIX) for part in name.split("/"))


def listed(pairs, include_hidden: bool) -> list[tuple[str, list[str]]]:
    """A graph listing (``get_topic_names_and_types()``, ``get_service_names_and_types()``), sorted, with
    hidden names left out unless asked for."""
    return sorted((n, t) for n, t in pairs if include_hidden or not is_hidden(n))


def print_listed(rows, show_types: bool) -> None:
    """One name a line, as ros2cli's ``list`` verbs print them (``-t``: ``name [type, ...]``)."""
    for name, types in rows:
        print(f"{name} [{', '.join(types)}]" if show_types else name)


def add_node_listing_arguments(parser) -> None:
    """``-a`` and ``-c`` of ``ros2 node list`` and ``ros2 lifecycle nodes``."""
    parser.add_argument("-a", "--all", action="store_true", help="Display all nodes even hidden ones")
    parser.add_argument("-c", "--count-nodes", action="store_true", help="Only display the number of nodes discovered")


def resolve_name(name: str, what: str = "topic") -> str:
    """``vkd/action`` -> ``/vkd/action``: relative names resolve in the root namespace, as in ros2cli."""
    from rclpy.expand_topic_name import expand_topic_name
    from rclpy.validate_full_topic_name import validate_full_topic_name

    try:
        full = expand_topic_name(name, "ros2cli", "/")
        validate_full_topic_name(full, is_service=(what == "service"))
    except Exception as exc:  # rclpy raises ValueError or its own Invalid*NameException
        reason = str(exc).split(", at /")[0]  # rcl appends its source file
        raise CliError(f"Invalid {what} name '{name}': {reason}") from None
    return full


def import_interface(type_name: str, kind: str = "msg"):
    """``sensor_msgs/msg/Joy`` (or ``sensor_msgs/Joy``) -> the Python class; CliError if it cannot be."""
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], kind, parts[1]]
    if len(parts) != 3 or not all(parts) or parts[1] != kind:
        raise CliError(f"The passed {'message' if kind == 'msg' else 'service'} type '{type_name}' is invalid "
                       f"(expected e.g. {'sensor_msgs/msg/Joy' if kind == 'msg' else 'std_srvs/srv/Trigger'})")
    try:
        from rosidl_runtime_py.utilities import get_interface  # a ROS install has it; pip installs need not
    except ImportError:
        get_interface = None
    if get_interface is not None:
        try:
            return get_interface("/".join(parts))
        except (AttributeError, ImportError, ValueError):
            pass  # the import below says what is missing
    try:
        return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ModuleNotFoundError, AttributeError):
        raise CliError(f"The type '{type_name}' is invalid: cannot import {parts[2]} from {parts[0]}.{parts[1]} "
                       "in this Python (is the package installed or the workspace overlaid?)") from None


def subscription_qos(publishers, *, reliability=None, durability=None, depth=None, latched=True):
    """A QoS that matches every publisher offered on the topic (ros2cli's adaptation).

    Starts from the sensor-data profile (best effort, volatile, depth 5); reliable only if every
    publisher is, transient-local only if every publisher is (and ``latched``). Explicit settings win.
    """
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy, qos_profile_sensor_data, QoSProfile

    qos = QoSProfile(history=qos_profile_sensor_data.history, depth=qos_profile_sensor_data.depth,
                     reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE)
    if publishers:
        if all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers):
            qos.reliability = ReliabilityPolicy.RELIABLE
        if latched and all(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in publishers):
            qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
    if reliability:
        qos.reliability = ReliabilityPolicy.get_from_short_key(reliability)
    if durability:
        qos.durability = DurabilityPolicy.get_from_short_key(durability)
    if depth:
        qos.depth = depth
    return qos


class Session:
    """One hidden node (``_ros2cli_<pid>``) in its own context, spun by hand."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        from vkd_env.dds import use_vkd_profile

        use_vkd_profile()  # as vkd's nodes: `topic hz` on full-size frames measures them, not UDP fragmenting
        self._rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f"_ros2cli_{os.getpid()}", context=self.context,
                                      start_parameter_services=False, enable_rosout=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    def close(self) -> None:
        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        finally:
            self._rclpy.try_shutdown(context=self.context)

    # -- spinning ---------------------------------------------------------------------------------
    def spin_once(self, timeout: float = 0.05) -> None:
        check_stop()
        self.executor.spin_once(timeout_sec=timeout)
        check_stop()

    def spin_until(self, predicate, timeout: float | None) -> bool:
        """Spin until ``predicate()``; False once ``timeout`` seconds (None: forever) have passed."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not predicate():
            if deadline is not None and time.monotonic() >= deadline:
                return False
            self.spin_once()
        return True

    # -- the graph --------------------------------------------------------------------------------
    def _signature(self):
        n = self.node
        return (sorted(n.get_node_names_and_namespaces()), sorted(n.get_topic_names_and_types()),
                sorted(n.get_service_names_and_types()))

    def settle(self, ready=None, timeout: float = DEFAULT_SPIN_TIME) -> bool:
        """Listen to discovery for ``timeout`` s, or with ``ready`` until ``ready()`` holds and the graph has
        been quiet for a moment; whether ``ready()`` held."""
        start = last_change = time.monotonic()
        seen = None
        while True:
            self.spin_once()
            now = time.monotonic()
            if ready is None:
                if now - start >= timeout:
                    return True
                continue
            signature = self._signature()
            if signature != seen:
                seen, last_change = signature, now
            ok = bool(ready())
            if ok and now - last_change >= QUIET_S:
                return True
            if now - start >= timeout:
                return ok

    def node_names(self, include_hidden: bool = False) -> list[str]:
        names = []
        for name, namespace in self.node.get_node_names_and_namespaces():
            if name and (include_hidden or not name.startswith(HIDDEN_PREFIX)):
                names.append(namespace.rstrip("/") + "/" + name)
        return names

    def topic_types(self, topic: str) -> list[str] | None:
        for name, types in self.node.get_topic_names_and_types():
            if name == topic:
                return list(types)
        return None

    def service_types(self, service: str) -> list[str] | None:
        for name, types in self.node.get_service_names_and_types():
            if name == service:
                return list(types)
        return None

    # -- services ---------------------------------------------------------------------------------
    def call(self, srv_type, service: str, request, timeout: float | None):
        """Call ``service`` once; CliError if it is not there or does not answer within ``timeout``."""
        client = self.node.create_client(srv_type, service)
        try:
            if not self.spin_until(client.service_is_ready, timeout):
                raise CliError(f"Service {service} is not available (waited {timeout:g} s)")
            future = client.call_async(request)
            if not self.spin_until(future.done, timeout):
                raise CliError(f"No answer from {service} within {timeout:g} s")
            if future.exception() is not None:
                raise CliError(f"Exception while calling service {service}: {future.exception()}")
            return future.result()
        finally:
            self.node.destroy_client(client)
