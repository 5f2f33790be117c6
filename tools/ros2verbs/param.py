"""``ros2 param get|set|list``: a running node's parameters, through its parameter services."""
from __future__ import annotations

import sys

from .graph import CliError, Session, absolute_node_name


def add_parser(verbs, common) -> None:
    p = verbs.add_parser("param", help="Get, set or list a running node's parameters",
                         description="Read and change the parameters of running nodes "
                                     "(services <node>/get_parameters, set_parameters, list_parameters).")
    sub = p.add_subparsers(dest="verb", metavar="get|set|list")
    p.set_defaults(func=lambda _args: p.print_help() or 0)
    timeout = dict(type=float, default=5.0, metavar="N",
                   help="Seconds to wait for the node and its answer (default: %(default)s)")

    q = sub.add_parser("get", parents=[common], help="Get parameter",
                       description="Print a parameter's type and value, e.g. 'String value is: d8'.")
    q.add_argument("node", help="Name of the ROS node, e.g. /head_node")
    q.add_argument("name", help="Name of the parameter")
    q.add_argument("--hide-type", action="store_true", help="Hide the type information")
    q.add_argument("--timeout", **timeout)
    q.set_defaults(func=param_get)

    q = sub.add_parser("set", parents=[common], help="Set parameter",
                       description="Set a parameter; VALUE is read as YAML (true, 3, 0.5, [1, 2], else a string). "
                                   "The node may refuse it, with its reason.")
    q.add_argument("node", help="Name of the ROS node, e.g. /head_node")
    q.add_argument("name", help="Name of the parameter")
    q.add_argument("value", help="Value of the parameter")
    q.add_argument("--timeout", **timeout)
    q.set_defaults(func=param_set)

    q = sub.add_parser("list", parents=[common], help="Output a list of available parameters",
                       description="List a node's parameter names (every node's, without NODE).")
    q.add_argument("node", nargs="?", help="Name of the ROS node (default: all nodes)")
    q.add_argument("--timeout", **timeout)
    q.set_defaults(func=param_list)


def _parameter_node(s: Session, name: str, timeout: float) -> str:
    node = absolute_node_name(name)
    if not s.settle(ready=lambda: s.service_types(f"{node}/get_parameters"), timeout=timeout):
        if node in s.node_names(include_hidden=True):
            raise CliError(f"Node '{node}' has no parameter services")
        raise CliError("Node not found")
    return node


def describe_value(value) -> tuple[str, object] | None:
    """A ParameterValue -> (ros2cli's label, the value); None for 'not set'."""
    from rcl_interfaces.msg import ParameterType as T

    kinds = {
        T.PARAMETER_BOOL: ("Boolean value is:", lambda: value.bool_value),
        T.PARAMETER_INTEGER: ("Integer value is:", lambda: value.integer_value),
        T.PARAMETER_DOUBLE: ("Double value is:", lambda: value.double_value),
        T.PARAMETER_STRING: ("String value is:", lambda: value.string_value),
        T.PARAMETER_BYTE_ARRAY: ("Byte values are:", lambda: list(value.byte_array_value)),
        T.PARAMETER_BOOL_ARRAY: ("Boolean values are:", lambda: list(value.bool_array_value)),
        T.PARAMETER_INTEGER_ARRAY: ("Integer values are:", lambda: list(value.integer_array_value)),
        T.PARAMETER_DOUBLE_ARRAY: ("Double values are:", lambda: list(value.double_array_value)),
        T.PARAMETER_STRING_ARRAY: ("String values are:", lambda: list(value.string_array_value)),
    }
    if value.type == T.PARAMETER_NOT_SET:
        return None
    if value.type not in kinds:
        raise CliError(f"Unknown parameter type '{value.type}'")
    label, get = kinds[value.type]
    return label, get()


def parse_value(text: str):
    """VALUE as ros2cli reads it: YAML scalars and uniform lists keep their type, anything else is a string."""
    import yaml
    from rcl_interfaces.msg import ParameterType as T, ParameterValue

    try:
        parsed = yaml.safe_load(text)
    except yaml.YAMLError:
        parsed = text
    pv = ParameterValue()
    if isinstance(parsed, bool):
        pv.type, pv.bool_value = T.PARAMETER_BOOL, parsed
    elif isinstance(parsed, int):
        pv.type, pv.integer_value = T.PARAMETER_INTEGER, parsed
    elif isinstance(parsed, float):
        pv.type, pv.double_value = T.PARAMETER_DOUBLE, parsed
    elif isinstance(parsed, list) and parsed and all(isinstance(v, bool) for v in parsed):
        pv.type, pv.bool_array_value = T.PARAMETER_BOOL_ARRAY, parsed
    elif isinstance(parsed, list) and parsed and all(isinstance(v, int) and not isinstance(v, bool) for v in parsed):
        pv.type, pv.integer_array_value = T.PARAMETER_INTEGER_ARRAY, parsed
    elif isinstance(parsed, list) and parsed and all(isinstance(v, float) for v in parsed):
        pv.type, pv.double_array_value = T.PARAMETER_DOUBLE_ARRAY, parsed
    elif isinstance(parsed, list) and parsed and all(isinstance(v, str) for v in parsed):
        pv.type, pv.string_array_value = T.PARAMETER_STRING_ARRAY, parsed
    else:
        pv.type, pv.string_value = T.PARAMETER_STRING, text
    return pv


def param_get(args) -> int:
    from rcl_interfaces.srv import GetParameters

    with Session() as s:
        node = _parameter_node(s, args.node, args.timeout)
        result = s.call(GetParameters, f"{node}/get_parameters", GetParameters.Request(names=[args.name]),
                        args.timeout)
    # an undeclared name gets an empty answer, a declared one without a value PARAMETER_NOT_SET
    described = describe_value(result.values[0]) if result.values else None
    if described is None:
        raise CliError("Parameter not set")
    label, value = described
    print(value if args.hide_type else f"{label} {value}")
    return 0


def param_set(args) -> int:
    from rcl_interfaces.msg import Parameter
    from rcl_interfaces.srv import SetParameters

    request = SetParameters.Request(parameters=[Parameter(name=args.name, value=parse_value(args.value))])
    with Session() as s:
        node = _parameter_node(s, args.node, args.timeout)
        results = s.call(SetParameters, f"{node}/set_parameters", request, args.timeout).results
    if not results:
        raise CliError(f"Setting parameter failed: {node} gave no result")
    if results[0].successful:
        print("Set parameter successful" + (f": {results[0].reason}" if results[0].reason else ""))
        return 0
    print("Setting parameter failed" + (f": {results[0].reason}" if results[0].reason else ""))
    return 1


def param_list(args) -> int:
    from rcl_interfaces.srv import ListParameters

    with Session() as s:
        if args.node:
            nodes = [_parameter_node(s, args.node, args.timeout)]
        else:
            s.settle(timeout=args.spin_time)
            nodes = sorted(n for n in s.node_names() if s.service_types(f"{n}/list_parameters"))
        for node in nodes:
            try:
                names = s.call(ListParameters, f"{node}/list_parameters", ListParameters.Request(),
                               args.timeout).result.names
            except CliError as exc:
                print(exc, file=sys.stderr)
                continue
            if not args.node:
                print(f"{node}:")
            for name in sorted(names):
                print(f"  {name}")
    return 0
