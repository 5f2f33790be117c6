"""Where vkd finds ``ros2``, which private DDS domain a loop it starts runs on, and in which namespace."""
from __future__ import annotations

import fcntl
import os
import re
import shutil
import sys

from vkd_env.errors import VkdError

#: Domains vkd takes for the loops it starts itself (``vkd record``, evaluation over ROS, benches).
PRIVATE_DOMAINS = range(51, 101)
#: Where the domain locks live: machine-wide like the DDS domains themselves (not ``$TMPDIR``).
LOCK_DIR = "/tmp"
_claimed: dict[int, int] = {}  # domain -> the fd of its lock file, held while this process lives


def signal_group(proc, sig: int) -> None:
    """Signal a node's whole process group (``ros2 run`` and the node it started); gone already is fine."""
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass


def ros2_command() -> str:
    return shutil.which("ros2") or os.path.join(os.path.dirname(sys.executable), "ros2")


def claim_domain(domains: range = PRIVATE_DOMAINS) -> int:
    """A ROS_DOMAIN_ID from ``domains`` that no other process on this machine has claimed.

    Inside 0..101, the range whose DDS ports stay below Linux's ephemeral ports. Never this shell's own
    ``ROS_DOMAIN_ID``, so a loop does not talk to the user's other nodes. The claim is an exclusive
    ``flock`` on ``/tmp/vkd-ros-domain-<id>.lock`` (any user may take it: the file is world-writable),
    released when the process ends (also when it is killed), so two loops started at once -- two test
    runs, two ``vkd record`` -- never share a domain. A lock file that cannot be opened counts as
    taken. A process asking again gets the domain it already holds.

    Raises:
        VkdError: every domain of ``domains`` is taken.
    """
    for domain in domains:
        if domain in _claimed:
            return domain
    own = os.environ.get("ROS_DOMAIN_ID", "")
    start = os.getpid() % len(domains)
    for k in range(len(domains)):
        domain = domains[(start + k) % len(domains)]
        if str(domain) == own:
            continue
        path = os.path.join(LOCK_DIR, f"vkd-ros-domain-{domain}.lock")
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError:
            continue  # another user's lock file we may not open: taken
        try:
            if os.fstat(fd).st_uid == os.getuid():
                os.fchmod(fd, 0o666)  # whoever comes next, of any user, can take it in turn
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        _claimed[domain] = fd
        return domain
    raise VkdError(f"every ROS domain in {domains.start}..{domains.stop - 1} is taken by another vkd process",
                   "wait for the other loops to finish, or pass a domain yourself (--domain-id)")


def private_domain() -> int:
    """The private ROS_DOMAIN_ID (51..100) of this process's loops: :func:`claim_domain`."""
    return claim_domain(PRIVATE_DOMAINS)


_NAMESPACE = re.compile(r"^(/[A-Za-z_][A-Za-z0-9_]*)+$")


def check_namespace(text: str) -> str:
    """``text`` as an absolute ROS namespace (``robot1`` -> ``/robot1``; ``""`` or ``/`` -> ``/``).

    Raises:
        VkdError: not a ROS namespace (tokens of letters, digits and ``_``, not starting with a digit).
    """
    ns = "/" + text.strip().strip("/") if text.strip().strip("/") else "/"
    if "//" in text or (ns != "/" and (not _NAMESPACE.match(ns) or "__" in ns)):
        raise VkdError(f"--namespace {text!r} is not a ROS namespace",
                       "pass e.g. --namespace /robot1 (letters, digits and _, separated by /, not starting with a digit)")
    return ns


def namespace_args(namespace: str | None) -> list[str]:
    """The ``--ros-args`` remapping that starts a node in ``namespace`` (nothing for the root namespace)."""
    ns = check_namespace(namespace or "/")
    return [] if ns == "/" else ["-r", f"__ns:={ns}"]
