"""Where vkd finds ``ros2`` and which private DDS domain a loop it starts runs on."""
from __future__ import annotations

import os
import shutil
import sys


def ros2_command() -> str:
    return shutil.which("ros2") or os.path.join(os.path.dirname(sys.executable), "ros2")


def private_domain() -> int:
    """A ROS_DOMAIN_ID for a private loop, in 51..100.

    Inside 0..101, the range whose DDS ports stay below Linux's ephemeral ports; taken from the
    process id, and never this shell's own ``ROS_DOMAIN_ID``, so a loop does not talk to the
    user's other nodes.
    """
    own = os.environ.get("ROS_DOMAIN_ID", "0")
    domain = 51 + os.getpid() % 50
    return domain if str(domain) != own else 51 + (domain - 50) % 50
