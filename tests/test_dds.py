"""vkd's Fast DDS profile (``vkd_env.dds``): when it applies, that it parses, and that a node really runs with it.

The check on a running node reads its memory map: Fast DDS maps its shared-memory segment from
``/dev/shm/fastrtps_<id>``, so the mapping's size is the segment size the participant was made with
(4 MB with vkd's profile, 512 KB with Fast DDS's defaults).
"""
from __future__ import annotations

import os
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from vkd_env.dds import PROFILE, PROFILE_VARS, use_vkd_profile

SEGMENT = 4 * 1024 * 1024
NS = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def test_the_profile_is_set_only_where_nothing_else_decides(tmp_path):
    env: dict[str, str] = {}
    assert "vkd's profile" in use_vkd_profile(env, cwd=tmp_path) and env == {PROFILE_VARS[0]: str(PROFILE)}
    assert "vkd's profile" in use_vkd_profile(env, cwd=tmp_path) and env == {PROFILE_VARS[0]: str(PROFILE)}  # inherited
    for var in PROFILE_VARS:  # the user's own file, under either name, wins
        env = {var: "/etc/mine.xml"}
        assert "/etc/mine.xml" in use_vkd_profile(env, cwd=tmp_path) and env == {var: "/etc/mine.xml"}
    env = {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}
    assert "cyclonedds" in use_vkd_profile(env, cwd=tmp_path) and PROFILE_VARS[0] not in env
    env = {"VKD_FASTDDS_PROFILE": "off"}
    assert "defaults" in use_vkd_profile(env, cwd=tmp_path) and PROFILE_VARS[0] not in env
    env = {"FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}  # e.g. a container without a shared IPC namespace
    assert "UDPv4" in use_vkd_profile(env, cwd=tmp_path) and PROFILE_VARS[0] not in env
    (tmp_path / "DEFAULT_FASTRTPS_PROFILES.xml").write_text("<profiles/>")  # Fast DDS loads this one itself
    env = {}
    assert "working directory" in use_vkd_profile(env, cwd=tmp_path) and env == {}


def test_the_profile_keeps_fast_dds_transports_with_4_mb_segments():
    root = ET.parse(PROFILE).getroot()
    kinds = {d.findtext("f:transport_id", namespaces=NS): d for d in root.iterfind(".//f:transport_descriptor", NS)}
    assert sorted(d.findtext("f:type", namespaces=NS) for d in kinds.values()) == ["SHM", "UDPv4"]
    shm = next(d for d in kinds.values() if d.findtext("f:type", namespaces=NS) == "SHM")
    assert int(shm.findtext("f:segment_size", namespaces=NS)) == SEGMENT
    participant = root.find(".//f:participant", NS)
    assert participant.get("is_default_profile") == "true"
    used = [t.text for t in participant.iterfind(".//f:userTransports/f:transport_id", NS)]
    assert sorted(used) == sorted(kinds)  # both declared transports are in use: nothing left unreachable
    # the installed copy users export for their own drivers is this file
    installed = Path(__file__).resolve().parents[1] / "ros2_ws" / "install" / "vkd_env" / "share" / "vkd_env" / "config"
    assert (installed / "fastdds.xml").read_bytes() == PROFILE.read_bytes()


def shm_segments(pid: int) -> list[int]:
    """Sizes of the Fast DDS shared-memory segments ``pid`` has mapped (its own and its peers')."""
    sizes: dict[str, int] = {}
    for line in Path(f"/proc/{pid}/maps").read_text().splitlines():
        fields = line.split()
        if len(fields) >= 6 and Path(fields[5]).name.startswith("fastrtps_") and "port" not in fields[5]:
            lo, hi = (int(x, 16) for x in fields[0].split("-"))
            sizes[fields[5]] = sizes.get(fields[5], 0) + hi - lo
    return sorted(sizes.values())


@pytest.mark.ros
@pytest.mark.parametrize("setting", ["vkd", "off"])
def test_a_node_runs_with_4_mb_shared_memory_segments_unless_turned_off(procs, monkeypatch, setting):
    from vkd_train.launch.processes import private_domain

    for var in (*PROFILE_VARS, "FASTDDS_BUILTIN_TRANSPORTS"):  # the test process's own choice is not the node's
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("VKD_FASTDDS_PROFILE", "on" if setting == "vkd" else "off")
    # a domain no other participant of this run is in: every segment the node maps is its own
    monkeypatch.setenv("ROS_DOMAIN_ID", str(private_domain()))
    node = procs.python("from vkd_env.env_node import main; main()", env=dict(os.environ))
    deadline, sizes = time.monotonic() + 60, []
    while time.monotonic() < deadline and not sizes:
        assert node.poll() is None, procs.log(node)
        time.sleep(0.2)
        sizes = shm_segments(node.pid)
    assert sizes, f"no Fast DDS segment mapped after 60 s\n{procs.log(node)}"
    time.sleep(1.0)  # rmw's own transports come up too (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST adds a default one)
    sizes = shm_segments(node.pid)
    if setting == "vkd":
        assert max(sizes) >= SEGMENT, sizes
    else:
        assert max(sizes) < SEGMENT // 4, sizes  # Fast DDS's 512 KB default
