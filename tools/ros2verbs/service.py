"""``ros2 service list|type|call``: the services in the graph; one call, printed as ros2cli does."""
from __future__ import annotations

import time

from .graph import CliError, Session, import_interface, listed, print_listed, resolve_name
from .yamlmsg import is_message


def add_parser(verbs, common) -> None:
    p = verbs.add_parser("service", help="Services: list, type, call",
                         description="List the services of the running ROS 2 graph and call one.")
    sub = p.add_subparsers(dest="subverb", metavar="SUBVERB")
    p.set_defaults(func=lambda _args: p.print_help() or 0)

    q = sub.add_parser("list", parents=[common], help="Output a list of available services",
                       description="List the services that nodes serve, sorted.")
    q.add_argument("-t", "--show-types", action="store_true", help="Additionally show the service type")
    q.add_argument("-c", "--count-services", action="store_true",
                   help="Only display the number of services discovered")
    q.add_argument("--include-hidden-services", action="store_true", help="Consider hidden services as well")
    q.set_defaults(func=service_list)

    q = sub.add_parser("type", parents=[common], help="Output a service's type",
                       description="Print the type of a service.")
    q.add_argument("service_name", help="Name of the ROS service (e.g. '/vkd/reset')")
    q.set_defaults(func=service_type)

    q = sub.add_parser(
        "call", parents=[common], help="Call a service",
        description="Call a service once (or at --rate) and print the request and the response. Waits for the "
                    "service to appear (up to --timeout). Example: ros2 service call /vkd/reset std_srvs/srv/Trigger")
    q.add_argument("service_name", help="Name of the ROS service to call (e.g. '/vkd/reset')")
    q.add_argument("service_type", help="Type of the ROS service (e.g. 'std_srvs/srv/Trigger')")
    q.add_argument("values", nargs="?", default="{}",
                   help="Values to fill the request with in YAML format (e.g. '{data: true}'); default: the "
                        "request's defaults")
    q.add_argument("-r", "--rate", metavar="N", type=float, help="Repeat the call at a specific rate in Hz")
    q.add_argument("--timeout", metavar="N", type=float,
                   help="Give up after N seconds without the service or its answer (default: wait, as ros2cli does)")
    q.set_defaults(func=service_call)


def service_list(args) -> int:
    with Session() as s:
        s.settle(timeout=args.spin_time)
        services = listed(s.node.get_service_names_and_types(), args.include_hidden_services)
    if args.count_services:
        print(len(services))
    else:
        print_listed(services, args.show_types)
    return 0


def service_type(args) -> int:
    service = resolve_name(args.service_name, "service")
    with Session() as s:
        if not s.settle(ready=lambda: s.service_types(service), timeout=args.spin_time):
            raise CliError(f"Unknown service '{service}'")
        print(*s.service_types(service), sep="\n")
    return 0


def fill_message(msg, values, where: str = "") -> None:
    """Set ``msg``'s fields from a YAML mapping (nested mappings fill nested messages)."""
    if values is None:
        return
    if not isinstance(values, dict):
        raise CliError(f"Failed to populate field: expected a YAML mapping such as '{{field: value}}', got {values!r}")
    fields = list(msg.get_fields_and_field_types())
    for key, value in values.items():
        name = f"{where}{key}"
        if key not in fields:
            raise CliError(f"Failed to populate field: '{name}' is not a field of {type(msg).__name__} "
                           f"(fields: {', '.join(fields) or 'none'})")
        current = getattr(msg, key)
        if is_message(current) and isinstance(value, dict):
            fill_message(current, value, f"{name}.")
            continue
        if isinstance(current, (bool, int, float, str)) and not isinstance(value, type(current)):
            try:  # YAML's 1 for a float field, 'yes' or 1 for a bool one: converted as ros2cli does
                value = type(current)(value)
            except (TypeError, ValueError) as exc:
                raise CliError(f"Failed to populate field '{name}': {exc}") from None
        try:
            setattr(msg, key, value)
        except (AssertionError, TypeError, ValueError) as exc:
            raise CliError(f"Failed to populate field '{name}': {exc or 'wrong type'}") from None


def service_call(args) -> int:
    import yaml

    if args.rate is not None and args.rate <= 0:
        raise CliError("rate must be greater than zero")
    service = resolve_name(args.service_name, "service")
    srv_class = import_interface(args.service_type, "srv")
    if not (hasattr(srv_class, "Request") and hasattr(srv_class, "Response")):
        raise CliError(f"The passed type '{args.service_type}' is not a service")
    try:
        values = yaml.safe_load(args.values)
    except yaml.YAMLError as exc:
        raise CliError(f"The values are not valid YAML: {' '.join(str(exc).split())}") from None
    request = srv_class.Request()
    fill_message(request, values)
    parts = args.service_type.split("/")
    wanted = f"{parts[0]}/srv/{parts[-1]}"
    with Session() as s:
        # before this call's client exists, the graph's types of the service are its servers'
        if s.settle(ready=lambda: s.service_types(service), timeout=args.spin_time):
            types = s.service_types(service)
            if wanted not in types:
                raise CliError(f"Service {service} has type {', '.join(types)}, not {wanted}")
        client = s.node.create_client(srv_class, service)
        if not s.spin_until(client.service_is_ready, 0.5):
            print("waiting for service to become available...", flush=True)
            if not s.spin_until(client.service_is_ready, args.timeout):
                raise CliError(f"Service {service} did not become available within {args.timeout:g} s")
        while True:
            print(f"requester: making request: {request!r}\n", flush=True)
            started = time.monotonic()
            future = client.call_async(request)
            if not s.spin_until(future.done, args.timeout):
                raise CliError(f"No response from {service} within {args.timeout:g} s")
            if future.exception() is not None:
                raise CliError(f"Exception while calling service: {future.exception()!r}")
            print(f"response:\n{future.result()!r}\n", flush=True)
            if args.rate is None:
                return 0
            s.spin_until(lambda: time.monotonic() >= started + 1.0 / args.rate, None)

