"""``ros2 lifecycle nodes|get|set|list``: managed nodes, through their lifecycle_msgs services.

A managed node serves ``<node>/get_state``, ``<node>/change_state``, ``<node>/get_available_transitions``
and ``<node>/get_transition_graph``. ``set`` checks the transition against the node's available ones
first: one the current state does not allow is refused with the state and what it does allow.
"""
from __future__ import annotations

import argparse
import sys

from .graph import CliError, Session, absolute_node_name, add_node_listing_arguments


def add_parser(verbs, common) -> None:
    p = verbs.add_parser("lifecycle", help="Managed (lifecycle) nodes: nodes, get, set, list",
                         description="Query and change the state of managed (lifecycle) nodes.")
    sub = p.add_subparsers(dest="subverb", metavar="SUBVERB")
    p.set_defaults(func=lambda _args: p.print_help() or 0)
    # what get, set and list share: which nodes count, and how long to wait for their services
    target = argparse.ArgumentParser(add_help=False)
    target.add_argument("--include-hidden-nodes", action="store_true", help="Consider hidden nodes as well")
    target.add_argument("--timeout", type=float, default=10.0, metavar="N",
                        help="Seconds to wait for the node's lifecycle services (default: %(default)s)")

    q = sub.add_parser("nodes", parents=[common], help="Output a list of nodes with lifecycle",
                       description="List the nodes that serve lifecycle_msgs/srv/GetState on <node>/get_state.")
    add_node_listing_arguments(q)
    q.set_defaults(func=lifecycle_nodes)

    q = sub.add_parser("get", parents=[common, target], help="Get lifecycle state for one or more nodes",
                       description="Print a managed node's current state as 'label [id]', e.g. 'unconfigured [1]'. "
                                   "Without a node: every managed node's, one per line.")
    q.add_argument("node_name", nargs="?", help="Name of the ROS node (default: all managed nodes)")
    q.set_defaults(func=lifecycle_get)

    q = sub.add_parser("set", parents=[common, target], help="Trigger lifecycle state transition",
                       description="Ask a managed node to make a transition (by label, e.g. 'configure', or id). "
                                   "A transition its current state does not allow is refused with the reason.")
    q.add_argument("node_name", help="Name of the ROS node")
    q.add_argument("transition", help="The lifecycle transition: configure, cleanup, activate, deactivate, "
                                      "shutdown, or its id")
    q.set_defaults(func=lifecycle_set)

    q = sub.add_parser("list", parents=[common, target], help="Output a list of available transitions",
                       description="List the transitions available from the node's current state "
                                   "(-a: every transition of its state machine), with start and goal states.")
    q.add_argument("node_name", help="Name of the ROS node")
    q.add_argument("-a", "--all", action="store_true", help="Display all existing transitions")
    q.set_defaults(func=lifecycle_list)


def _managed_nodes(s: Session, include_hidden: bool) -> list[str]:
    services = dict((name, types) for name, types in s.node.get_service_names_and_types())
    return sorted(n for n in s.node_names(include_hidden=include_hidden)
                  if "lifecycle_msgs/srv/GetState" in services.get(f"{n}/get_state", ()))


def _find(s: Session, node_name: str, args) -> str:
    full = absolute_node_name(node_name)
    if not s.settle(ready=lambda: full in _managed_nodes(s, True), timeout=args.spin_time):
        if full in s.node_names(include_hidden=True):
            raise CliError(f"Node '{full}' is not a managed (lifecycle) node: it has no {full}/get_state service")
        raise CliError("Node not found")
    return full


def _state(s: Session, node: str, timeout: float):
    from lifecycle_msgs.srv import GetState

    return s.call(GetState, f"{node}/get_state", GetState.Request(), timeout).current_state


def _transitions(s: Session, node: str, timeout: float, graph: bool = False):
    from lifecycle_msgs.srv import GetAvailableTransitions  # the type of get_transition_graph too

    service = f"{node}/get_transition_graph" if graph else f"{node}/get_available_transitions"
    return s.call(GetAvailableTransitions, service, GetAvailableTransitions.Request(), timeout).available_transitions


def lifecycle_nodes(args) -> int:
    with Session() as s:
        s.settle(timeout=args.spin_time)
        names = _managed_nodes(s, args.all)
    if args.count_nodes:
        print(len(names))
    else:
        for name in names:
            print(name)
    return 0


def lifecycle_get(args) -> int:
    with Session() as s:
        if args.node_name:
            nodes = [_find(s, args.node_name, args)]
        else:
            s.settle(timeout=args.spin_time)
            nodes = _managed_nodes(s, args.include_hidden_nodes)
        for node in nodes:
            state = _state(s, node, args.timeout)
            print(("" if args.node_name else f"{node}: ") + f"{state.label} [{state.id}]")
    return 0


def _describe(transitions) -> str:
    return "".join(f"\n- {t.transition.label} [{t.transition.id}]" for t in transitions) or "\n(none)"


def lifecycle_set(args) -> int:
    from lifecycle_msgs.srv import ChangeState

    with Session() as s:
        node = _find(s, args.node_name, args)
        available = _transitions(s, node, args.timeout)
        wanted = [t for t in available if args.transition in (t.transition.label, str(t.transition.id))]
        if not wanted:
            state = _state(s, node, args.timeout)
            known = {t.transition.label for t in _transitions(s, node, args.timeout, graph=True)}
            if args.transition in known:
                raise CliError(f"Transition '{args.transition}' is not allowed from the current state "
                               f"'{state.label}' [{state.id}] of {node}; available ones are:{_describe(available)}")
            raise CliError(f"Unknown transition requested, available ones are:{_describe(available)}")
        request = ChangeState.Request()
        request.transition = wanted[0].transition
        result = s.call(ChangeState, f"{node}/change_state", request, args.timeout)
        if result.success:
            print("Transitioning successful")
            return 0
        state = _state(s, node, args.timeout)
        print(f"Transitioning failed: the node refused '{args.transition}' and is now in state "
              f"'{state.label}' [{state.id}]", file=sys.stderr)
        return 1


def lifecycle_list(args) -> int:
    with Session() as s:
        node = _find(s, args.node_name, args)
        for t in _transitions(s, node, args.timeout, graph=args.all):
            print(f"- {t.transition.label} [{t.transition.id}]\n\tStart: {t.start_state.label}\n"
                  f"\tGoal: {t.goal_state.label}")
    return 0
