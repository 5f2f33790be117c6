"""The rosbag2 side of a KD bag: ``metadata.yaml`` (version 9, as rosbag2 Jazzy writes it) and the
flat ``custom_data`` form of its provenance. Shared by the writer and by repair."""
from __future__ import annotations

import json
import os
from pathlib import Path

import yaml

from vkd_env.errors import VkdError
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


#: The keys of ``rosbag2_bagfile_information`` that vkd reads.
REQUIRED_KEYS = ("version", "storage_identifier", "duration", "topics_with_message_count")


def read_metadata(path: Path) -> dict:
    """The ``rosbag2_bagfile_information`` of bag directory ``path``, checked for what vkd reads.

    Raises:
        VkdError: no metadata.yaml, or one that does not parse or lacks a key (named), with the fix.
    """
    path = Path(path)
    meta_file = path / "metadata.yaml"
    fix = f"not a bag, or a damaged or killed recording: `vkd bag repair {path}` rewrites metadata.yaml"
    if not meta_file.is_file():
        raise VkdError(f"{path} has no metadata.yaml", fix)
    try:
        doc = yaml.safe_load(meta_file.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise VkdError(f"{meta_file} does not parse ({type(error).__name__}: {str(error)[:200]})", fix) from None
    meta = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    if not isinstance(meta, dict):
        raise VkdError(f"{meta_file} has no rosbag2_bagfile_information mapping", fix)
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    topics = meta.get("topics_with_message_count")
    duration = meta.get("duration")
    if missing or not isinstance(duration, dict) or not isinstance(duration.get("nanoseconds", 0), (int, float)) \
            or not isinstance(topics, list) or not all(
            isinstance(t, dict) and isinstance(t.get("topic_metadata"), dict) for t in topics):
        raise VkdError(f"{meta_file} is damaged: " + (f"missing {', '.join(missing)}" if missing else
                                                     "duration or topics_with_message_count malformed"), fix)
    if meta.get("custom_data") is not None and not isinstance(meta["custom_data"], dict):
        raise VkdError(f"{meta_file} is damaged: custom_data is not a mapping", fix)
    return meta
