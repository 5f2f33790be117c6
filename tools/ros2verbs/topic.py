"""``ros2 topic list|info|type|echo|hz``: the topic graph, one topic's messages, its rate."""
from __future__ import annotations

import math
import sys
import time
from collections import deque

from .graph import (CliError, Session, import_interface, listed, print_listed, resolve_name,
                    subscription_qos)
from .yamlmsg import DEFAULT_TRUNCATE_LENGTH, is_message, to_yaml

DEFAULT_WINDOW = 10000


def _positive_float(text: str) -> float:
    import argparse

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
    if not value > 0:
        raise argparse.ArgumentTypeError("must be positive")
    return value


def _positive_int(text: str) -> int:
    import argparse

    if not text.isdigit() or int(text) == 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got '{text}'")
    return int(text)


def add_parser(verbs, common) -> None:
    p = verbs.add_parser("topic", help="Inspect topics: list, info, type, echo, hz",
                         description="Inspect the topics of the running ROS 2 graph.")
    sub = p.add_subparsers(dest="subverb", metavar="SUBVERB")
    p.set_defaults(func=lambda _args: p.print_help() or 0)

    q = sub.add_parser("list", parents=[common], help="Output a list of available topics",
                       description="List the topics that publishers or subscriptions use.")
    q.add_argument("-t", "--show-types", action="store_true", help="Additionally show the topic type")
    q.add_argument("-c", "--count-topics", action="store_true", help="Only display the number of topics discovered")
    q.add_argument("--include-hidden-topics", action="store_true", help="Consider hidden topics as well")
    q.add_argument("-v", "--verbose", action="store_true", help="List publisher and subscriber counts per topic")
    q.set_defaults(func=topic_list)

    q = sub.add_parser("info", parents=[common], help="Print information about a topic",
                       description="Print a topic's type and how many publishers and subscriptions it has.")
    q.add_argument("topic_name", help="Name of the ROS topic (e.g. '/vkd/action'; relative names resolve in '/')")
    q.add_argument("-v", "--verbose", action="store_true",
                   help="Also print each publisher and subscription: node, type hash, GID and QoS profile")
    q.set_defaults(func=topic_info)

    q = sub.add_parser("type", parents=[common], help="Print a topic's type",
                       description="Print the message type of a topic.")
    q.add_argument("topic_name", help="Name of the ROS topic")
    q.set_defaults(func=topic_type)

    q = sub.add_parser(
        "echo", parents=[common], help="Output messages from a topic",
        description="Print the messages published on a topic as YAML, each followed by '---'. Waits for the "
                    "topic to appear if it does not exist yet. The QoS matches what the publishers offer "
                    "(reliable and transient-local only if all of them are), so a latched message is received.")
    q.add_argument("topic_name", help="Name of the ROS topic to listen to (e.g. '/vkd/observation')")
    q.add_argument("message_type", nargs="?",
                   help="Type of the messages (e.g. 'sensor_msgs/msg/Joy'); default: the type in the graph")
    q.add_argument("--once", action="store_true", help="Print the first message received and then exit")
    q.add_argument("--field", help="Echo a selected field of each message; '.' selects sub-fields "
                                   "(e.g. 'header.stamp')")
    q.add_argument("--timeout", metavar="N", type=_positive_float,
                   help="Give up after N seconds (exit 0 once subscribed, like ros2cli; 1 if the topic never appeared)")
    q.add_argument("--no-arr", action="store_true", help="Don't print array fields of messages (print their length)")
    q.add_argument("--no-str", action="store_true", help="Don't print string fields of messages (print their length)")
    q.add_argument("-l", "--truncate-length", type=int, default=DEFAULT_TRUNCATE_LENGTH, metavar="N",
                   help="Truncate arrays, bytes and strings to N elements (default: %(default)s)")
    q.add_argument("-f", "--full-length", action="store_true", help="Print arrays and strings in full")
    q.add_argument("--flow-style", action="store_true", help="Print collections in YAML flow style ([1, 2])")
    q.add_argument("--qos-reliability", choices=("reliable", "best_effort"),
                   help="Override the reliability (default: compatible with the publishers)")
    q.add_argument("--qos-durability", choices=("transient_local", "volatile"),
                   help="Override the durability (default: compatible with the publishers)")
    q.add_argument("--qos-depth", type=_positive_int, metavar="N", help="Queue depth (default: 5)")
    q.set_defaults(func=topic_echo)

    q = sub.add_parser(
        "hz", parents=[common], help="Print the average publishing rate to screen",
        description="Print the rate at which messages arrive on a topic, about once a second, with the min, max "
                    "and standard deviation of the intervals over the last WINDOW messages. Until Ctrl-C.")
    q.add_argument("topic_name", help="Name of the ROS topic to listen to (e.g. '/vkd/action')")
    q.add_argument("-w", "--window", dest="window_size", type=_positive_int, default=DEFAULT_WINDOW, metavar="WINDOW",
                   help="window size, in # of messages, for calculating rate (default: %(default)s)")
    q.set_defaults(func=topic_hz)


# -- list, info, type ---------------------------------------------------------------------------
def topic_list(args) -> int:
    with Session() as s:
        s.settle(timeout=args.spin_time)
        topics = listed(s.node.get_topic_names_and_types(), args.include_hidden_topics)
        if args.count_topics:
            print(len(topics))
        elif args.verbose:
            for label, count in (("Published", s.node.count_publishers), ("Subscribed", s.node.count_subscribers)):
                print(f"{label} topics:")
                for name, types in topics:
                    n = count(name)
                    if n:
                        who = "publisher" if label == "Published" else "subscriber"
                        print(f" * {name} [{', '.join(types)}] {n} {who}{'s' if n > 1 else ''}")
                print()
        else:
            print_listed(topics, args.show_types)
    return 0


def _known_topic(s: Session, args) -> tuple[str, list[str]]:
    topic = resolve_name(args.topic_name)
    if not s.settle(ready=lambda: s.topic_types(topic), timeout=args.spin_time):
        raise CliError(f"Unknown topic '{topic}'")
    return topic, s.topic_types(topic)


def topic_info(args) -> int:
    topic = resolve_name(args.topic_name)
    with Session() as s:
        s.settle(timeout=args.spin_time)  # the whole time: the counts need every participant, not just one
        types = s.topic_types(topic)
        if types is None:
            raise CliError(f"Unknown topic '{topic}'")
        end = "\n\n" if args.verbose else "\n"
        print(f"Type: {types[0] if len(types) == 1 else ', '.join(types)}", end=end)
        print(f"Publisher count: {s.node.count_publishers(topic)}", end=end)
        if args.verbose:
            for info in s.node.get_publishers_info_by_topic(topic):
                print(info, end=end)
        print(f"Subscription count: {s.node.count_subscribers(topic)}", end=end)
        if args.verbose:
            for info in s.node.get_subscriptions_info_by_topic(topic):
                print(info, end=end)
    return 0


def topic_type(args) -> int:
    with Session() as s:
        _topic, types = _known_topic(s, args)
        print(*types, sep="\n")
    return 0


# -- echo and hz --------------------------------------------------------------------------------
def _wait_for_type(s: Session, topic: str, spin_time: float, deadline: float | None):
    """The topic's message class once the graph has it; None if ``deadline`` passes first."""
    def published() -> bool:  # a topic seen through a subscription alone may have publishers not found yet
        return bool(s.topic_types(topic)) and bool(s.node.get_publishers_info_by_topic(topic))

    first = spin_time if deadline is None else max(0.0, min(spin_time, deadline - time.monotonic()))
    if not s.settle(ready=published, timeout=first) and not s.topic_types(topic):
        print(f"WARNING: topic [{topic}] does not appear to be published yet", file=sys.stderr, flush=True)
        left = None if deadline is None else max(0.0, deadline - time.monotonic())
        if not s.spin_until(lambda: s.topic_types(topic), left):
            return None
        s.settle(ready=published, timeout=min(spin_time, 1.0))
    types = s.topic_types(topic)
    if len(types) > 1:
        raise CliError(f"Cannot echo topic '{topic}', as it contains more than one type: [{', '.join(types)}]")
    return import_interface(types[0])


def _field_path(field: str | None, msg_class, type_label: str) -> list[str]:
    """``header.stamp`` -> ["header", "stamp"], checked against the type (CliError naming the fields)."""
    if field is None:
        return []
    path = [p for p in field.split(".") if p]
    if not path:
        raise CliError(f"Invalid field value '{field}'")
    value = msg_class()
    for i, part in enumerate(path):
        where = ".".join(path[:i]) or type_label
        if not is_message(value):
            raise CliError(f"Invalid field '{field}': '{where}' is not a message, it has no field '{part}'")
        fields = list(value.get_fields_and_field_types())
        if part not in fields:
            raise CliError(f"Invalid field '{field}': '{where}' has no field '{part}' (fields: {', '.join(fields)})")
        value = getattr(value, part)
    return path


def topic_echo(args) -> int:
    topic = resolve_name(args.topic_name)
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    with Session() as s:
        if args.message_type:
            msg_class = import_interface(args.message_type)
            s.settle(ready=lambda: s.node.get_publishers_info_by_topic(topic), timeout=args.spin_time)
        else:
            msg_class = _wait_for_type(s, topic, args.spin_time, deadline)
            if msg_class is None:
                raise CliError(f"Timed out after {args.timeout:g} s: topic [{topic}] was never published")
        type_label = f"{msg_class.__module__.split('.')[0]}/msg/{msg_class.__name__}"
        path = _field_path(args.field, msg_class, type_label)
        received: deque = deque()
        overrides = dict(reliability=args.qos_reliability, durability=args.qos_durability, depth=args.qos_depth)

        def subscribe(publishers):
            qos = subscription_qos(publishers, **overrides)
            return s.node.create_subscription(msg_class, topic, lambda msg: received.append(msg), qos)

        publishers = s.node.get_publishers_info_by_topic(topic)
        subscription = subscribe(publishers)
        truncate = None if args.full_length else args.truncate_length
        next_look = time.monotonic()
        while True:
            if not publishers and time.monotonic() >= next_look:
                # subscribed before any publisher was known: once they are, subscribe again if they are
                # transient-local (only a transient-local subscription gets the message they hold)
                next_look = time.monotonic() + 0.2
                publishers = s.node.get_publishers_info_by_topic(topic)
                wanted = subscription_qos(publishers, **overrides)
                if publishers and wanted.durability != subscription.qos_profile.durability:
                    s.node.destroy_subscription(subscription)
                    subscription = subscribe(publishers)
            while received:
                value = received.popleft()
                for part in path:
                    value = getattr(value, part)
                text = to_yaml(value, truncate_length=truncate, no_arr=args.no_arr, no_str=args.no_str,
                               flow_style=args.flow_style)
                sys.stdout.write(text + "---\n")
                sys.stdout.flush()
                if args.once:
                    return 0
            if deadline is not None and time.monotonic() >= deadline:
                return 0
            s.spin_once(0.1 if deadline is None else max(0.0, min(0.1, deadline - time.monotonic())))


class RateStats:
    """Arrival times of a topic's messages -> ros2cli's hz report, once per second of messages."""

    def __init__(self, window: int) -> None:
        self.intervals: deque = deque(maxlen=window)
        self.last_ns: int | None = None
        self.printed_ns: int | None = None

    def arrived(self, t_ns: int) -> None:
        if self.last_ns is not None and t_ns >= self.last_ns:
            self.intervals.append(t_ns - self.last_ns)
        elif self.last_ns is not None:  # the clock went back: start over
            self.intervals.clear()
        self.last_ns = t_ns

    def report(self) -> str | None:
        """The next report, or None until a second's worth of new messages has come in."""
        if not self.intervals:
            return None
        if self.printed_ns is None:
            self.printed_ns = self.last_ns
            return None
        if self.last_ns < self.printed_ns + 1_000_000_000:
            return None
        self.printed_ns = self.last_ns
        n = len(self.intervals)
        mean = sum(self.intervals) / n
        std = math.sqrt(sum((x - mean) ** 2 for x in self.intervals) / n)
        rate = 1e9 / mean if mean > 0 else 0.0
        return (f"average rate: {rate:.3f}\n\tmin: {min(self.intervals) * 1e-9:.3f}s "
                f"max: {max(self.intervals) * 1e-9:.3f}s std dev: {std * 1e-9:.5f}s window: {n}")


def topic_hz(args) -> int:
    topic = resolve_name(args.topic_name)
    with Session() as s:
        msg_class = _wait_for_type(s, topic, args.spin_time, None)
        # volatile: a latched message arrives at once and is no interval
        qos = subscription_qos(s.node.get_publishers_info_by_topic(topic), latched=False)
        stats = RateStats(args.window_size)

        def on_message(_raw, info) -> None:
            stamp = info.get("received_timestamp") if isinstance(info, dict) else None
            stats.arrived(stamp or time.time_ns())

        s.node.create_subscription(msg_class, topic, on_message, qos, raw=True)  # raw: no decoding cost
        while True:
            s.spin_once(0.1)
            text = stats.report()
            if text is not None:
                print(text, flush=True)

