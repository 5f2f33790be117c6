"""The ``ros2`` stand-in's command line: parse, run one verb, answer every mistake in one line.

A verb reports a user mistake or an unmet condition by raising :class:`CliError` (one line on
stderr, exit 1, as ros2cli prints a verb's returned message); argparse answers bad usage (exit 2);
Ctrl-C exits 130 and SIGTERM 143, without a traceback. An unexpected exception is a bug in this
stand-in: it is reported in one line too, with ``VKD_ROS2_DEBUG=1`` to see the traceback.
"""
from __future__ import annotations

import argparse
import os
import sys

from . import lifecycle, node, param, run, service, topic
from .graph import DEFAULT_SPIN_TIME, CliError, Interrupted, install_signal_handlers

VERBS = (run, param, node, topic, service, lifecycle)
AVAILABLE = "run, param, node, topic, service, lifecycle"
INSTEAD = {
    "bag": "use `vkd bag info|play|repair` (bags are rosbag2 directories with MCAP storage)",
    "launch": "use `vkd launch --namespace /robot1 --head angle` (env_node + head_node in a namespace), "
              "or `vkd record` / `vkd demo`, which start the nodes they need",
    "pkg": "`ros2 run PKG EXE` works; executables live in ros2_ws/install/PKG/lib/PKG/",
    "interface": "message fields: python -c 'from sensor_msgs.msg import Joy; print(Joy.get_fields_and_field_types())'",
    "action": "vkd's nodes serve no actions (`ros2 node info NODE` lists a node's action servers)",
    "daemon": "this stand-in needs no daemon: each call discovers the graph itself (see --spin-time)",
}


def _spin_time(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got '{text}'") from None
    if value < 0:
        raise argparse.ArgumentTypeError("must not be negative")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ros2",
        description="vkd's stand-in for the ROS 2 CLI (ros2cli is not installed here; where it is, `ros2` is the "
                    f"real one). Verbs: {AVAILABLE}. `ros2 VERB --help` and `ros2 VERB SUBVERB --help` explain "
                    "each; docs/ros2_cli.md shows their output.")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--spin-time", type=_spin_time, default=DEFAULT_SPIN_TIME, metavar="S",
                        help="Seconds to listen to discovery (there is no daemon): a list listens this long, a "
                             "lookup of one node, topic or service stops once it is found (default: %(default)s)")
    verbs = parser.add_subparsers(dest="verb_group", metavar="VERB")
    for module in VERBS:
        module.add_parser(verbs, common)
    return parser


def _not_available(verb: str) -> int:
    hint = INSTEAD.get(verb, "see `ros2 --help` for what this stand-in offers")
    print(f"ros2 {verb}: not available here. ros2cli is not installed (it does not install from the package "
          f"index); this ros2 command offers only: {AVAILABLE}. Instead, {hint}.", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    verbs = {m.__name__.rsplit(".", 1)[-1] for m in VERBS}
    if argv and not argv[0].startswith("-") and argv[0] not in verbs:
        return _not_available(argv[0])
    try:
        sys.stdout.reconfigure(line_buffering=True)  # output reaches a pipe or file line by line, like ros2cli's
    except (AttributeError, ValueError):
        pass
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0
    if args.verb_group != "run":  # `run` forwards the signals to its child instead
        install_signal_handlers()
    try:
        return args.func(args)
    except CliError as exc:
        print(exc, file=sys.stderr)
        return exc.code
    except Interrupted as exc:
        return exc.code
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `ros2 topic echo ... | head`: the reader left; nothing more to write
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:  # a bug here, not the user's: one line, the traceback on request
        if os.environ.get("VKD_ROS2_DEBUG"):
            raise
        print(f"ros2 {args.verb_group}: unexpected error: {type(exc).__name__}: {exc} "
              "(VKD_ROS2_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 1
