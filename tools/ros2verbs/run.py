"""``ros2 run PKG EXE [ARGS...]``, the way ros2run does it.

* the package prefix comes from the ament index (``AMENT_PREFIX_PATH``),
* the executable is the file named EXE under ``<prefix>/lib/PKG/``,
* the remaining arguments (``--ros-args -p name:=value`` included) pass through,
* SIGINT and SIGTERM are forwarded to the child, and the child's exit code is returned.
"""
from __future__ import annotations

import argparse
import os
import shlex
import signal
import subprocess

from .graph import CliError


def add_parser(verbs, _common) -> None:
    p = verbs.add_parser("run", help="Run a package specific executable",
                         description="Run the executable EXE of package PKG (<prefix>/lib/PKG/EXE through the "
                                     "ament index), passing the remaining arguments and forwarding Ctrl-C.")
    p.add_argument("--prefix", help="Prefix command, which should go before the executable")
    p.add_argument("package_name", help="Name of the ROS package")
    p.add_argument("executable_name", help="Name of the executable")
    p.add_argument("argv", nargs=argparse.REMAINDER, help="Pass arbitrary arguments to the executable")
    p.set_defaults(func=run)


def find_executable(package: str, executable: str) -> str:
    """Resolve ``<prefix of package>/lib/<package>/<executable>`` through the ament index."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        prefix = get_package_prefix(package)
    except (PackageNotFoundError, ValueError, LookupError):
        raise CliError(
            f"Package '{package}' not found. Is the workspace built and overlaid? "
            "Run `make setup`, then `source .venv/bin/activate` (AMENT_PREFIX_PATH="
            f"{os.environ.get('AMENT_PREFIX_PATH', '<unset>')})."
        ) from None
    folder = os.path.join(prefix, "lib", package)
    path = os.path.join(folder, executable)
    if not (os.path.isfile(path) and os.access(path, os.X_OK)):
        found = sorted(os.listdir(folder)) if os.path.isdir(folder) else []
        raise CliError(
            f"No executable found: '{executable}' in package '{package}' "
            f"({folder}). Executables there: {', '.join(found) or 'none'}."
        )
    return path


def run(args: argparse.Namespace) -> int:
    cmd = [find_executable(args.package_name, args.executable_name)] + list(args.argv)
    if args.prefix:
        cmd = shlex.split(args.prefix) + cmd
    child = subprocess.Popen(cmd)

    def forward(signum, _frame):
        if child.poll() is None:
            child.send_signal(signum)

    signal.signal(signal.SIGINT, forward)
    signal.signal(signal.SIGTERM, forward)
    code = child.wait()  # wait() retries on EINTR itself
    # The child is gone: later signals are ignored, or one landing while Python shuts down (it
    # restores the default handlers then) would kill this process and hide the child's exit code.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # Like a shell: a child killed by signal N gives 128 + N.
    return code if code >= 0 else 128 - code
