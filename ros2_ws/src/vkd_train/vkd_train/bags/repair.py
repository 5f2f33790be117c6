"""``vkd bag repair PATH``: makes the bag of a killed (or failed) recording readable again, in place.

A recorder killed with SIGKILL, or stopped by a write error, leaves an MCAP file without its
summary and footer, and no metadata.yaml. Repair scans the file's records from the start, keeps
every complete chunk together with its message indexes, cuts the file after the last complete one
(what follows is an unfinished block), and appends a data-end record, a summary (schemas,
channels, statistics, chunk and metadata indexes) and the footer. Then it writes metadata.yaml,
with the provenance from ``vkd_provenance.json`` (or the MCAP ``vkd`` metadata record). It needs
only a few kilobytes of free space. A bag that is already complete is left as it is (metadata.yaml
is rewritten if missing).
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

from vkd_env.errors import VkdError
from vkd_train.bags.metadata import flat_provenance, rosbag2_metadata, write_metadata_yaml

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MINDEX = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07
OP_METADATA, OP_DATA_END = 0x0C, 0x0F


def _str(buf: bytes, at: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, at)
    return buf[at + 4: at + 4 + n].decode(), at + 4 + n


def _map(buf: bytes, at: int) -> tuple[dict[str, str], int]:
    (n,) = struct.unpack_from("<I", buf, at)
    end, at, out = at + 4 + n, at + 4, {}
    while at < end:
        k, at = _str(buf, at)
        v, at = _str(buf, at)
        out[k] = v
    return out, end


@dataclass
class ChunkInfo:
    start: int
    end: int  # end of its last message index
    start_time: int
    end_time: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    channel_counts: dict[int, int]
    index_offsets: dict[int, int] = field(default_factory=dict)
    index_end: int = 0

    @property
    def complete(self) -> bool:
        return set(self.channel_counts) <= set(self.index_offsets)


def _chunk_channels(body: bytes, found: "Scan | None" = None) -> tuple[ChunkInfo, dict[int, int]]:
    t0, t1, usize, _crc = struct.unpack_from("<QQQI", body, 0)
    compression, at = _str(body, 28)
    (rlen,) = struct.unpack_from("<Q", body, at)
    data = body[at + 8: at + 8 + rlen]
    if compression == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
    elif compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(data)
    counts: dict[int, int] = {}
    pos = 0
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == OP_MESSAGE:
            (cid,) = struct.unpack_from("<H", data, pos + 9)
            counts[cid] = counts.get(cid, 0) + 1
        elif found is not None and op in (OP_SCHEMA, OP_CHANNEL):  # writers may put these in chunks
            found.add_record(op, bytes(data[pos:pos + 9 + length]))
        pos += 9 + length
    info = ChunkInfo(0, 0, t0, t1, compression, rlen, usize, counts)
    return info, counts


@dataclass
class Scan:
    schemas: list[tuple[int, bytes]] = field(default_factory=list)   # (id, raw record)
    channels: dict[int, tuple[str, bytes]] = field(default_factory=dict)  # id -> (topic, raw record)
    chunks: list[ChunkInfo] = field(default_factory=list)
    metadata: list[tuple[int, int, str, dict]] = field(default_factory=list)  # offset, length, name, map
    cut: int = len(MAGIC)
    finished: bool = False

    def add_record(self, op: int, raw: bytes) -> None:
        body = raw[9:]
        if op == OP_SCHEMA:
            (sid,) = struct.unpack_from("<H", body, 0)
            if sid not in {i for i, _ in self.schemas}:
                self.schemas.append((sid, raw))
        else:
            cid, _schema = struct.unpack_from("<HH", body, 0)
            topic, _ = _str(body, 4)
            self.channels.setdefault(cid, (topic, raw))


def scan(buf: bytes) -> Scan:
    if not buf.startswith(MAGIC):
        raise VkdError("not an MCAP file (bad magic)", "pass a bag directory written by vkd record")
    s, pos = Scan(), len(MAGIC)
    open_chunk: ChunkInfo | None = None
    while pos + 9 <= len(buf):
        op, length = struct.unpack_from("<BQ", buf, pos)
        end = pos + 9 + length
        if end > len(buf):
            break  # truncated record: the end of what survived
        body = buf[pos + 9: end]
        if op == OP_MINDEX and open_chunk is not None:
            (cid,) = struct.unpack_from("<H", body, 0)
            open_chunk.index_offsets[cid] = pos
            open_chunk.end = end
            if open_chunk.complete:
                s.chunks.append(open_chunk)
                s.cut = end
                open_chunk = None
            pos = end
            continue
        if open_chunk is not None:  # a chunk not followed by all its indexes: stop before it
            open_chunk = None
            break
        if op == OP_HEADER:
            s.cut = end
        elif op in (OP_SCHEMA, OP_CHANNEL):
            s.add_record(op, buf[pos:end])
            s.cut = end
        elif op == OP_METADATA:
            name, at = _str(body, 0)
            values, _ = _map(body, at)
            s.metadata.append((pos, end - pos, name, values))
            s.cut = end
        elif op == OP_CHUNK:
            info, _ = _chunk_channels(body, s)
            info.start, info.end = pos, end
            if not info.channel_counts:
                s.chunks.append(info)
                s.cut = end
            else:
                open_chunk = info
        elif op == OP_DATA_END:
            s.finished = buf.endswith(MAGIC)
            break
        else:
            s.cut = end
        pos = end
    return s


def _summary(s: Scan, data_end_at: int) -> bytes:
    from mcap.data_stream import RecordBuilder
    from mcap.records import ChunkIndex, DataEnd, Footer, MetadataIndex, Statistics

    out = RecordBuilder()
    DataEnd(data_section_crc=0).write(out)
    head = bytes(out.end())
    summary_start = data_end_at + len(head)
    parts = [raw for _, raw in s.schemas] + [raw for _, raw in s.channels.values()]
    counts: dict[int, int] = {}
    for c in s.chunks:
        for cid, n in c.channel_counts.items():
            counts[cid] = counts.get(cid, 0) + n
    rb = RecordBuilder()
    times = [c.start_time for c in s.chunks if c.channel_counts] + [c.end_time for c in s.chunks if c.channel_counts]
    Statistics(message_count=sum(counts.values()), schema_count=len(s.schemas), channel_count=len(s.channels),
               attachment_count=0, metadata_count=len(s.metadata), chunk_count=len(s.chunks),
               message_start_time=min(times) if times else 0, message_end_time=max(times) if times else 0,
               channel_message_counts=counts).write(rb)
    for c in s.chunks:
        first_index = min(c.index_offsets.values()) if c.index_offsets else c.end
        ChunkIndex(message_start_time=c.start_time, message_end_time=c.end_time, chunk_start_offset=c.start,
                   chunk_length=first_index - c.start, message_index_offsets=dict(c.index_offsets),
                   message_index_length=c.end - first_index, compression=c.compression,
                   compressed_size=c.compressed_size, uncompressed_size=c.uncompressed_size).write(rb)
    for offset, length, name, _ in s.metadata:
        MetadataIndex(offset=offset, length=length, name=name).write(rb)
    body = b"".join(parts) + bytes(rb.end())
    ft = RecordBuilder()
    Footer(summary_start=summary_start, summary_offset_start=0, summary_crc=0).write(ft)
    return head + body + bytes(ft.end()) + MAGIC


def repair(path: str | Path) -> dict:
    """Repair the bag directory ``path`` in place; returns what was kept."""
    path = Path(path)
    files = sorted(path.glob("*.mcap")) if path.is_dir() else []
    if not files:
        raise VkdError(f"{path} is not a bag directory with an .mcap file", "pass the directory given to vkd record --out")
    mcap_path = files[0]
    buf = mcap_path.read_bytes()
    s = scan(buf)
    topics = {cid: topic for cid, (topic, _) in s.channels.items()}
    counts: dict[str, int] = {}
    for c in s.chunks:
        for cid, n in c.channel_counts.items():
            counts[topics[cid]] = counts.get(topics[cid], 0) + n
    times = [t for c in s.chunks if c.channel_counts for t in (c.start_time, c.end_time)]
    lost = len(buf) - s.cut
    if not s.finished:
        with open(mcap_path, "r+b") as f:
            f.truncate(s.cut)
            f.seek(s.cut)
            f.write(_summary(s, s.cut))
    provenance_file = path / "vkd_provenance.json"
    if provenance_file.is_file():
        provenance = flat_provenance(json.loads(provenance_file.read_text()))
    else:
        provenance = next((m for _, _, name, m in s.metadata if name == "vkd"), {})
    if not s.finished or not (path / "metadata.yaml").is_file():
        meta = rosbag2_metadata(path, counts, min(times) if times else 0, max(times) if times else 0, provenance)
        meta["rosbag2_bagfile_information"]["relative_file_paths"] = [mcap_path.name]
        meta["rosbag2_bagfile_information"]["files"][0]["path"] = mcap_path.name
        write_metadata_yaml(path, meta)
    return {"path": str(path), "was_complete": s.finished, "bytes_dropped": 0 if s.finished else lost,
            "chunks": len(s.chunks), "messages": counts}
