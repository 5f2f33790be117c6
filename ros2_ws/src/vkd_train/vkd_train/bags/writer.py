"""Writes KD bags: rosbag2 directories (metadata.yaml version 9) with one MCAP file.

Steps are written in blocks: the small parts of a block (features, actions, transitions, episode
results) go into chunks of their own, then the block's images. Each block is flushed to the OS,
so a killed recorder loses at most the block in progress, and a reader of the feature-level topics
decompresses only the small chunks (the image chunks are skipped through the chunk index).

``close()`` finishes the MCAP (summary, statistics, chunk and message indexes), stores the rosbag2
metadata as an MCAP metadata record ``rosbag2`` and writes ``metadata.yaml``. An existing path is
never overwritten.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import yaml

from vkd_env.errors import VkdError
from vkd_train.bags import schema as bf
from vkd_train.bags.metadata import MCAP_LIBRARY, bag_file_name, flat_provenance, rosbag2_metadata, write_metadata_yaml

IMAGE_CHUNK_BYTES = 1 << 20  # observation bytes per image chunk (mcap's default chunk size)


class KDBagWriter:
    def __init__(self, path: str | Path, provenance: dict, block_steps: int = 64, compression: str = "zstd"):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        if self.path.exists():
            raise VkdError(f"{self.path} already exists; a bag is never overwritten",
                           "choose a new --out, or remove the old bag yourself")
        try:
            self.path.mkdir(parents=True)
            (self.path / "vkd_provenance.json").write_text(json.dumps(provenance, indent=2))
            self.stream = open(self.path / bag_file_name(self.path), "wb")
        except OSError as error:
            raise VkdError(f"cannot create the bag at {self.path}: {error.strerror or error}",
                           "pick a writable location with free space for --out") from None
        self.provenance = flat_provenance(provenance)
        self.block_steps = block_steps
        kinds = {"zstd": CompressionType.ZSTD, "none": CompressionType.NONE, "lz4": CompressionType.LZ4}
        # chunks end only where flush_block ends them (a block's small parts; its images every ~1 MiB, between
        # steps): a killed recorder's last complete chunk never holds a step's observation without its frame
        # (seen with mcap's own 1 MiB cut: 700 observations, 699 frames after a SIGKILL and repair)
        self.writer = Writer(self.stream, compression=kinds[compression], chunk_size=2**62)
        self.writer.start(profile="ros2", library=MCAP_LIBRARY)
        self.channels = {}
        for topic, typename in bf.TYPES.items():
            schema = self.writer.register_schema(name=typename, encoding="ros2msg", data=bf.msgdef(typename).encode())
            self.channels[topic] = self.writer.register_channel(
                topic=topic, message_encoding="cdr", schema_id=schema,
                metadata={"offered_qos_profiles": yaml.safe_dump(bf.QOS), "topic_type_hash": bf.type_hash(typename)})
        self.writer.add_metadata("vkd", self.provenance)
        self.counts = {t: 0 for t in bf.TYPES}
        self.start, self.end = None, None
        self.small: list[tuple[str, int, bytes]] = []
        self.images: list[tuple[int, bytes]] = []
        self.steps = 0
        self.steps_flushed = 0
        self.closed = False
        self.writer.flush()
        self.good_offset = self.stream.tell()

    def _note(self, stamp: int) -> None:
        self.start = stamp if self.start is None else min(self.start, stamp)
        self.end = stamp if self.end is None else max(self.end, stamp)

    def add_step(self, stamp: int, obs: bytes, features: bytes, action: bytes, transition: bytes) -> None:
        """All parts of one completed step, logged at the step's stamp."""
        self.small += [(bf.FEATURES, stamp, features), (bf.ACTION, stamp, action), (bf.TRANSITION, stamp, transition)]
        self.images.append((stamp, obs))
        self.steps += 1
        if len(self.images) >= self.block_steps:
            self.flush_block()

    def add_episode(self, stamp: int, data: bytes) -> None:
        self.small.append((bf.EPISODE, stamp, data))

    def flush_block(self) -> None:
        """Write the buffered small parts, then the images, each into chunks of their own."""
        for topic, stamp, data in self.small:
            self._write(topic, stamp, data)
        self.writer.flush()
        pending = 0
        for stamp, data in self.images:
            self._write(bf.OBS, stamp, data)  # a subclass may write the step's other images with it
            pending += len(data)
            if pending >= IMAGE_CHUNK_BYTES:
                self.writer.flush()
                pending = 0
        self.writer.flush()
        self.small, self.images = [], []
        self.steps_flushed = self.steps
        self.good_offset = self.stream.tell()

    def _write(self, topic: str, stamp: int, data: bytes) -> None:
        self.writer.add_message(self.channels[topic], log_time=stamp, data=data, publish_time=stamp,
                                sequence=self.counts[topic])
        self.counts[topic] += 1
        self._note(stamp)

    def metadata(self) -> dict:
        return rosbag2_metadata(self.path, self.counts, self.start or 0, self.end or 0, self.provenance)

    def close(self) -> None:
        if self.closed:
            return
        self.flush_block()
        meta = self.metadata()
        self.writer.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(meta, sort_keys=False)})
        self.writer.finish()
        self.stream.close()
        write_metadata_yaml(self.path, meta)
        self.closed = True

    def abandon(self) -> None:
        """After a write error: cut the file back to the last complete block and close it properly
        (in place, so it needs almost no free space: ``repair(in_place=True)`` only truncates after
        the last record it proved sound, and copies instead if anything before it is damaged).
        Raises if even that fails."""
        from vkd_train.bags.repair import repair

        try:
            self.stream.close()
        except OSError:
            pass
        self.closed = True
        os.truncate(self.path / bag_file_name(self.path), self.good_offset)
        repair(self.path, in_place=True)
