"""The rosbag2 side of a KD bag: ``metadata.yaml`` (version 9, as rosbag2 Jazzy writes it) and the
flat ``custom_data`` form of its provenance. Shared by the writer and by repair."""
from __future__ import annotations

import json
import os
from pathlib import Path

import yaml

from vkd_train.bags import schema as bf

MCAP_LIBRARY = "vkd-0.1.0 (mcap python)"


def bag_file_name(path: Path) -> str:
    return f"{path.name}_0.mcap"


def rosbag2_metadata(path: Path, counts: dict[str, int], start: int, end: int, custom_data: dict | None) -> dict:
    """The rosbag2 Jazzy (version 9) metadata of a one-file MCAP bag."""
    duration = max(0, end - start) if counts and sum(counts.values()) else 0
    total = sum(counts.values())
    return {"rosbag2_bagfile_information": {
        "version": 9,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start if total else 0},
        "message_count": total,
        "topics_with_message_count": [
            {"topic_metadata": {"name": topic, "type": bf.TYPES[topic], "serialization_format": "cdr",
                                "offered_qos_profiles": bf.QOS, "type_description_hash": bf.type_hash(bf.TYPES[topic])},
             "message_count": counts.get(topic, 0)}
            for topic in bf.TYPES],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [bag_file_name(path)],
        "files": [{"path": bag_file_name(path), "starting_time": {"nanoseconds_since_epoch": start if total else 0},
                   "duration": {"nanoseconds": duration}, "message_count": total}],
        "custom_data": {k: str(v) for k, v in (custom_data or {}).items()},
        "ros_distro": "jazzy",
    }}


def write_metadata_yaml(path: Path, metadata: dict) -> None:
    tmp = path / "metadata.yaml.tmp"
    tmp.write_text(yaml.safe_dump(metadata, sort_keys=False))
    os.replace(tmp, path / "metadata.yaml")


def flat_provenance(provenance: dict) -> dict[str, str]:
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in provenance.items()}
