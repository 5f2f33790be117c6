"""Which Fast DDS settings a vkd process runs with: vkd's profile for full-size frames, unless the user chose.

Fast DDS sends a message through shared memory only if it fits the writer's segment (512 KB by
default); a full-size camera frame (600x400 rgb8 is 720 KB) then goes over UDP in 64 KB fragments,
which costs a third of the loop's rate and triples its p99 latency here. ``fastdds.xml`` (next to this
module, installed as ``share/vkd_env/config/fastdds.xml``) keeps Fast DDS's own transports with 4 MB
segments. :func:`use_vkd_profile` points the process at it before its first participant is made (Fast
DDS reads the file once per process; nodes started from this process inherit it), and leaves alone a
profile the user chose, Fast DDS's builtin transports chosen by ``FASTDDS_BUILTIN_TRANSPORTS`` (e.g.
``UDPv4`` in a container without a shared IPC namespace), another RMW, or ``VKD_FASTDDS_PROFILE=off``.
What applies is kept in :data:`applied` (the nodes log it at debug level).

Each participant maps its 4 MB segment in ``/dev/shm`` (Fast DDS's default: 512 KB); a process killed
with SIGKILL leaves its segment behind, as with Fast DDS's defaults.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import MutableMapping

#: vkd's Fast DDS participant profile.
PROFILE = Path(__file__).with_name("fastdds.xml")
#: The variables Fast DDS reads a profile file from (the first is what vkd sets).
PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
#: Files Fast DDS loads from the working directory when no variable names one.
CWD_PROFILES = ("DEFAULT_FASTRTPS_PROFILES.xml", "DEFAULT_FASTDDS_PROFILES.xml")
FAST_DDS_RMWS = ("rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")
#: What the last :func:`use_vkd_profile` found applies ("" before the first call).
applied = ""


def use_vkd_profile(environ: MutableMapping[str, str] = os.environ, cwd: Path | None = None) -> str:
    """Set ``FASTRTPS_DEFAULT_PROFILES_FILE`` to vkd's profile where nothing else decides; say what applies."""
    global applied
    applied = _decide(environ, cwd)
    return applied


def _decide(environ: MutableMapping[str, str], cwd: Path | None) -> str:
    rmw = environ.get("RMW_IMPLEMENTATION") or FAST_DDS_RMWS[0]
    if rmw not in FAST_DDS_RMWS:
        return f"{rmw} with its own settings (vkd's profile is for Fast DDS)"
    for var in PROFILE_VARS:
        if environ.get(var) == str(PROFILE):  # set by a vkd process that started this one
            return f"Fast DDS with vkd's profile {PROFILE} (4 MB shared-memory segments, from {var})"
        if environ.get(var):
            return f"Fast DDS with the user's profile {environ[var]} ({var})"
    if environ.get("FASTDDS_BUILTIN_TRANSPORTS"):
        return f"Fast DDS with the user's builtin transports FASTDDS_BUILTIN_TRANSPORTS={environ['FASTDDS_BUILTIN_TRANSPORTS']}"
    try:
        folder = Path(cwd) if cwd is not None else Path.cwd()
    except OSError:  # the working directory was removed: Fast DDS finds no file there either
        folder = None
    for name in CWD_PROFILES if folder is not None else ():
        if (folder / name).is_file():
            return f"Fast DDS with the user's profile {name} of the working directory"
    if environ.get("VKD_FASTDDS_PROFILE", "").strip().lower() in ("0", "off", "false", "no"):
        return "Fast DDS defaults (VKD_FASTDDS_PROFILE=off)"
    environ[PROFILE_VARS[0]] = str(PROFILE)
    return f"Fast DDS with vkd's profile {PROFILE} (4 MB shared-memory segments for full-size frames)"
