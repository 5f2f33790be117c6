"""``ros2 node list|info``: the nodes in the graph and one node's endpoints."""
from __future__ import annotations

import sys

from .graph import (CliError, Session, absolute_node_name, add_node_listing_arguments, is_hidden,
                    split_node_name)


def add_parser(verbs, common) -> None:
    p = verbs.add_parser("node", help="Inspect nodes: list, info",
                         description="Inspect the nodes of the running ROS 2 graph.")
    sub = p.add_subparsers(dest="subverb", metavar="SUBVERB")
    p.set_defaults(func=lambda _args: p.print_help() or 0)

    q = sub.add_parser("list", parents=[common], help="Output a list of available nodes",
                       description="List the full names of the running nodes, sorted.")
    add_node_listing_arguments(q)
    q.set_defaults(func=node_list)

    q = sub.add_parser("info", parents=[common], help="Output information about a node",
                       description="Print a node's subscribers, publishers, service servers and clients and "
                                   "action servers and clients, each with its type.")
    q.add_argument("node_name", help="Node name to request information (e.g. '/env_node')")
    q.add_argument("--include-hidden", action="store_true",
                   help="Display hidden topics, services, and actions as well")
    q.set_defaults(func=node_info)


def node_list(args) -> int:
    with Session() as s:
        s.settle(timeout=args.spin_time)
        names = sorted(s.node_names(include_hidden=args.all))
    if args.count_nodes:
        print(len(names))
        return 0
    if len(set(names)) < len(names):
        print("WARNING: Be aware that there are nodes in the graph that share an exact name, "
              "which can have unintended side effects.", file=sys.stderr)
    for name in names:
        print(name)
    return 0


def node_info(args) -> int:
    import rclpy.action

    full = absolute_node_name(args.node_name)
    with Session() as s:
        if not s.settle(ready=lambda: full in s.node_names(include_hidden=True), timeout=args.spin_time):
            raise CliError(f"Unable to find node '{full}'")
        count = s.node_names(include_hidden=True).count(full)
        if count > 1:
            print(f'There are {count} nodes in the graph with the exact name "{full}". '
                  "You are seeing information about only one of them.", file=sys.stderr)
        name, namespace = split_node_name(full)
        n = s.node
        sections = (
            ("Subscribers", n.get_subscriber_names_and_types_by_node(name, namespace)),
            ("Publishers", n.get_publisher_names_and_types_by_node(name, namespace)),
            ("Service Servers", n.get_service_names_and_types_by_node(name, namespace)),
            ("Service Clients", n.get_client_names_and_types_by_node(name, namespace)),
            ("Action Servers", rclpy.action.get_action_server_names_and_types_by_node(n, name, namespace)),
            ("Action Clients", rclpy.action.get_action_client_names_and_types_by_node(n, name, namespace)),
        )
        print(full)
        for title, entries in sections:
            print(f"  {title}:")
            for topic, types in sorted(entries):
                if args.include_hidden or not is_hidden(topic):
                    print(f"    {topic}: {', '.join(types)}")
    return 0
