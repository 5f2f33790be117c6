"""``vkd bag repair PATH``: makes the bag of a killed (or failed) recording readable again, never
destroying data.

A recorder killed with SIGKILL, or stopped by a write error, leaves an MCAP file without its
summary and footer, and no metadata.yaml; a damaged disk may leave a chunk that no longer reads.
Repair walks the file's records from the start, one at a time (only one record, at most
:data:`~vkd_train.bags.dataset.MAX_CHUNK_BYTES`, is in memory at once), and proves each chunk
readable: it decompresses within its declared size, its CRC matches, its records are complete.
Message indexes are optional in MCAP: a chunk is judged by its own records, never by them.

**What it writes (the default, ``in_place=False``).** If every record is sound and the file is
finished, nothing is written (metadata.yaml is rewritten if missing). Otherwise the original file
is renamed to ``<name>.mcap.orig`` (``.orig.1``, ... if that exists), kept byte for byte, and a
repaired ``<name>.mcap`` is streamed beside it: every record of the original except the chunks
proven unreadable (a CRC failure, corrupt compressed data, a record cut off by the end of the file)
and what follows the last complete record, with fresh message indexes for every chunk, a data-end
record, a summary (schemas, channels, statistics, chunk and metadata indexes) and the footer. It
needs free space for the repaired copy; when writing fails, the original is put back. The return
value says which: ``original`` (the kept file, or None when nothing was written) and ``repaired``.

**In place (``in_place=True``, used by ``KDBagWriter.abandon`` after a write error, when there is
no room for a copy).** Only when everything before the cut point is proven sound, so what is cut is
only the unfinished tail after the last complete record: the file is truncated there and the
summary appended (a few kilobytes). Anything else (a bad chunk in the middle) falls back to the
copying repair.

Then it writes metadata.yaml, with the provenance from ``vkd_provenance.json`` (or the MCAP ``vkd``
metadata record).
"""
from __future__ import annotations

import json
import os
import struct
from array import array
from dataclasses import dataclass, field
from pathlib import Path

from vkd_env.errors import VkdError
from vkd_train.bags.dataset import (MAGIC, MAX_CHUNK_BYTES, MESSAGE, OP_ATTACHMENT, OP_CHANNEL, OP_CHUNK,
                                    OP_DATA_END, OP_FOOTER, OP_HEADER, OP_MESSAGE, OP_METADATA, OP_MINDEX, OP_SCHEMA,
                                    RECORD, U16, U32, DatasetError, decompress_chunk, parse_chunk, scan_records)
from vkd_train.bags.metadata import flat_provenance, read_metadata, rosbag2_metadata, write_metadata_yaml

#: records of the data section that are copied as they are (the summary section is rebuilt)
KEPT = (OP_HEADER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_ATTACHMENT, OP_METADATA)
SUMMARY_OPS = (0x08, 0x0A, 0x0B, 0x0D, 0x0E)  # chunk/attachment/metadata index, statistics, summary offset
SMALL_RECORD = 16 * 1024 * 1024  # schema, channel, metadata records larger than this are not parsed
COPY_BUFFER = 1024 * 1024


def _str(buf, at: int) -> tuple[str, int]:
    (n,) = U32.unpack_from(buf, at)
    if n > len(buf) - at - 4:
        raise ValueError("string overruns its record")
    return bytes(buf[at + 4: at + 4 + n]).decode(), at + 4 + n


def _map(buf, at: int) -> tuple[dict[str, str], int]:
    (n,) = U32.unpack_from(buf, at)
    end, at, out = at + 4 + n, at + 4, {}
    if end > len(buf):
        raise ValueError("map overruns its record")
    while at < end:
        k, at = _str(buf, at)
        v, at = _str(buf, at)
        out[k] = v
    return out, end


@dataclass
class ChunkInfo:
    start: int          # offset of the chunk record in the original file
    length: int         # bytes of the chunk record
    start_time: int
    end_time: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    channel_counts: dict[int, int]
    index: dict[int, tuple[array, array]] = field(default_factory=dict)  # channel -> (log times, offsets)
    index_offsets: dict[int, int] = field(default_factory=dict)  # the original's message index records
    index_end: int = 0

    @property
    def end(self) -> int:
        return self.index_end or self.start + self.length


@dataclass
class Scan:
    schemas: dict[int, bytes] = field(default_factory=dict)   # id -> raw record
    channels: dict[int, tuple[str, bytes]] = field(default_factory=dict)  # id -> (topic, raw record)
    plan: list[tuple] = field(default_factory=list)  # ("copy", offset, length) | ("chunk", ChunkInfo)
    chunks: list[ChunkInfo] = field(default_factory=list)
    metadata: list[tuple[int, int, str, dict]] = field(default_factory=list)  # offset, length, name, map
    counts: dict[int, int] = field(default_factory=dict)  # unchunked messages per channel
    times: list[int] = field(default_factory=list)
    dropped: list[tuple[int, int, str]] = field(default_factory=list)  # offset, bytes, why
    cut: int = len(MAGIC)   # end of the last sound record
    size: int = 0
    finished: bool = False  # data end, summary and footer present

    def add_record(self, op: int, raw) -> None:
        body = memoryview(raw)[RECORD.size:]
        if op == OP_SCHEMA:
            (sid,) = U16.unpack_from(body, 0)
            self.schemas.setdefault(sid, bytes(raw))
        else:
            cid, _schema = struct.unpack_from("<HH", body, 0)
            topic, _ = _str(body, 4)
            self.channels.setdefault(cid, (topic, bytes(raw)))


def _read_chunk(path: Path, raw, pos: int, s: Scan) -> ChunkInfo:
    """Prove a chunk readable (DatasetError if not) and index its messages."""
    where = f"chunk at file offset {pos}"
    t0, t1, usize, crc, compression, comp = parse_chunk(raw, where, path)
    data = decompress_chunk(comp, compression, usize, crc, where, path)
    info = ChunkInfo(pos, len(raw), t0, t1, compression, len(comp), usize, {})
    inner = []
    for at, op, length in scan_records(data, where, path):
        if op == OP_MESSAGE:
            cid, _seq, log_time, _pub = MESSAGE.unpack_from(data, at + RECORD.size)
            if cid not in info.index:
                info.index[cid] = (array("Q"), array("Q"))
            info.index[cid][0].append(log_time)
            info.index[cid][1].append(at)
        elif op in (OP_SCHEMA, OP_CHANNEL):  # writers may put these in chunks
            inner.append((op, data[at:at + RECORD.size + length]))
    for op, rec in inner:
        try:
            s.add_record(op, rec)
        except (struct.error, ValueError, UnicodeDecodeError) as error:
            raise DatasetError(f"{path}: a {'schema' if op == OP_SCHEMA else 'channel'} record in the {where} is "
                               f"damaged ({error})", "the chunk is dropped") from None
    info.channel_counts = {cid: len(v[0]) for cid, v in info.index.items()}
    return info


def _summary_hint(f) -> tuple[list[int], dict, dict, bool]:
    """Chunk offsets, schemas and channels of the original summary, if it still reads (used to
    find the next chunk after a damaged record, and for schemas/channels lost with a chunk)."""
    from mcap.reader import make_reader

    try:
        f.seek(0)
        summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - a damaged summary is expected here; the scan does not need it
        return [], {}, {}, False
    if summary is None:
        return [], {}, {}, False
    return sorted(ci.chunk_start_offset for ci in summary.chunk_indexes), summary.schemas, summary.channels, True


def scan(f, path: Path = Path("bag")) -> Scan:
    """Walk the MCAP records of the open file ``f``, record by record."""
    s = Scan()
    s.size = os.fstat(f.fileno()).st_size
    f.seek(0)
    if f.read(len(MAGIC)) != MAGIC:
        raise VkdError(f"{path}: not an MCAP file (bad magic)", "pass a bag directory written by vkd record")
    hint, hint_schemas, hint_channels, hint_ok = _summary_hint(f)
    pos = len(MAGIC)
    open_chunk: ChunkInfo | None = None

    def resync(at: int, why: str) -> int | None:
        nxt = next((c for c in hint if c > at), None)
        if nxt is None:
            return None
        s.dropped.append((at, nxt - at, why))
        return nxt

    while True:
        f.seek(pos)
        head = f.read(RECORD.size)
        if len(head) < RECORD.size:
            if head:
                s.dropped.append((pos, len(head), "a record cut off by the end of the file"))
            break
        op, length = RECORD.unpack(head)
        end = pos + RECORD.size + length
        if op == OP_CHUNK and length > MAX_CHUNK_BYTES + 4096 and end <= s.size:
            raise DatasetError(f"{path}: the chunk at file offset {pos} has {length} bytes, more than the "
                               f"{MAX_CHUNK_BYTES}-byte ceiling a chunk is checked within",
                               "nothing was changed; this is not a bag vkd record writes")
        if end > s.size:
            nxt = resync(pos, f"a record (opcode {op:#04x}) of {length} bytes running past the end of the file")
            if nxt is None:
                s.dropped.append((pos, s.size - pos, f"a record (opcode {op:#04x}) cut off by the end of the file"))
                break
            pos, open_chunk = nxt, None
            continue
        if op == OP_MINDEX and open_chunk is not None:
            if length >= 2:
                (cid,) = U16.unpack(f.read(2))
                open_chunk.index_offsets[cid] = pos
            open_chunk.index_end = end
            s.cut = end
            pos = end
            continue
        open_chunk = None
        if op == OP_CHUNK:
            f.seek(pos)
            raw = f.read(RECORD.size + length)
            try:
                info = _read_chunk(path, raw, pos, s)
            except DatasetError as error:
                s.dropped.append((pos, RECORD.size + length, f"an unreadable chunk: {error.problem}"))
            else:
                s.chunks.append(info)
                s.plan.append(("chunk", info))
                open_chunk = info
                s.cut = end
        elif op == OP_DATA_END:
            f.seek(s.size - len(MAGIC))
            s.finished = (f.read(len(MAGIC)) == MAGIC and not s.dropped and hint_ok
                          and hint == sorted(c.start for c in s.chunks))  # and its summary reads and agrees
            break
        elif op == OP_FOOTER:
            break
        elif op in KEPT:
            if op in (OP_SCHEMA, OP_CHANNEL, OP_METADATA, OP_MESSAGE) and length <= SMALL_RECORD:
                f.seek(pos)
                raw = f.read(RECORD.size + length)
                try:
                    if op == OP_METADATA:
                        name, at = _str(raw, RECORD.size)
                        values, _ = _map(raw, at)
                        s.metadata.append((pos, RECORD.size + length, name, values))
                        s.cut = end
                        pos = end
                        continue
                    elif op == OP_MESSAGE:
                        if length < MESSAGE.size:
                            raise ValueError("message record too short")
                        cid, _seq, log_time, _pub = MESSAGE.unpack_from(raw, RECORD.size)
                        s.counts[cid] = s.counts.get(cid, 0) + 1
                        s.times.append(log_time)
                    else:
                        s.add_record(op, raw)
                except (struct.error, ValueError, UnicodeDecodeError) as error:
                    s.dropped.append((pos, RECORD.size + length, f"a damaged record (opcode {op:#04x}): {error}"))
                    pos = end
                    continue
            s.plan.append(("copy", pos, RECORD.size + length))
            s.cut = end
        elif op in SUMMARY_OPS or op == OP_MINDEX:
            pass  # rebuilt
        elif op == 0:  # not a record: the framing is lost
            nxt = resync(pos, f"bytes that are no record (opcode {op:#04x})")
            if nxt is None:
                s.dropped.append((pos, s.size - pos, f"bytes that are no record (opcode {op:#04x})"))
                break
            pos = nxt
            continue
        else:
            s.plan.append(("copy", pos, RECORD.size + length))  # an unknown (newer) record: kept
            s.cut = end
        pos = end
    for sid, schema in hint_schemas.items():  # schemas/channels whose records were lost with a chunk
        if sid not in s.schemas:
            from mcap.data_stream import RecordBuilder

            rb = RecordBuilder()
            schema.write(rb)
            s.schemas[sid] = bytes(rb.end())
    for cid, channel in hint_channels.items():
        if cid not in s.channels:
            from mcap.data_stream import RecordBuilder

            rb = RecordBuilder()
            channel.write(rb)
            s.channels[cid] = (channel.topic, bytes(rb.end()))
    return s


def _message_indexes(info: ChunkInfo, out, at: int) -> dict[int, int]:
    offsets = {}
    for cid, (times, positions) in sorted(info.index.items()):
        body_len = 2 + 4 + 16 * len(times)
        offsets[cid] = at
        out.write(RECORD.pack(OP_MINDEX, body_len) + struct.pack("<HI", cid, 16 * len(times)))
        pairs = array("Q", [0]) * (2 * len(times))
        pairs[0::2], pairs[1::2] = times, positions
        if struct.pack("=I", 1) != struct.pack("<I", 1):
            pairs.byteswap()
        out.write(pairs.tobytes())
        at += RECORD.size + body_len
    return offsets


def _summary(s: Scan, data_end_at: int, chunks: list[tuple[ChunkInfo, int, dict[int, int], int]],
             metadata: list[tuple[int, int, str]]) -> bytes:
    """Data end, summary and footer; ``chunks``: (chunk, its offset, its message index offsets, their end)."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import ChunkIndex, DataEnd, Footer, MetadataIndex, Statistics

    out = RecordBuilder()
    DataEnd(data_section_crc=0).write(out)
    head = bytes(out.end())
    summary_start = data_end_at + len(head)
    parts = list(s.schemas.values()) + [raw for _, raw in s.channels.values()]
    counts = dict(s.counts)
    for c, _, _, _ in chunks:
        for cid, n in c.channel_counts.items():
            counts[cid] = counts.get(cid, 0) + n
    times = list(s.times) + [t for c, _, _, _ in chunks if c.channel_counts for t in (c.start_time, c.end_time)]
    rb = RecordBuilder()
    Statistics(message_count=sum(counts.values()), schema_count=len(s.schemas), channel_count=len(s.channels),
               attachment_count=0, metadata_count=len(metadata), chunk_count=len(chunks),
               message_start_time=min(times) if times else 0, message_end_time=max(times) if times else 0,
               channel_message_counts=counts).write(rb)
    for c, at, index_offsets, index_end in chunks:
        ChunkIndex(message_start_time=c.start_time, message_end_time=c.end_time, chunk_start_offset=at,
                   chunk_length=c.length, message_index_offsets=dict(index_offsets),
                   message_index_length=index_end - (at + c.length), compression=c.compression,
                   compressed_size=c.compressed_size, uncompressed_size=c.uncompressed_size).write(rb)
    for offset, length, name in metadata:
        MetadataIndex(offset=offset, length=length, name=name).write(rb)
    body = b"".join(parts) + bytes(rb.end())
    ft = RecordBuilder()
    Footer(summary_start=summary_start, summary_offset_start=0, summary_crc=0).write(ft)
    return head + body + bytes(ft.end()) + MAGIC


def _copy(src, dst, offset: int, length: int) -> None:
    src.seek(offset)
    while length > 0:
        piece = src.read(min(COPY_BUFFER, length))
        if not piece:
            raise OSError(f"the original ended early at offset {offset}")
        dst.write(piece)
        length -= len(piece)


def _write_repaired(s: Scan, src, dst) -> None:
    """Stream the sound records of ``src`` into ``dst``, with fresh message indexes, then the summary."""
    dst.write(MAGIC)
    at = len(MAGIC)
    chunks, metadata = [], []
    items = [(p[1], p) if p[0] == "copy" else (p[1].start, p) for p in s.plan]
    items += [(offset, ("meta", offset, length, name)) for offset, length, name, _ in s.metadata]
    for _, item in sorted(items, key=lambda x: x[0]):
        if item[0] == "chunk":
            c = item[1]
            _copy(src, dst, c.start, c.length)
            start = at
            at += c.length
            offsets = _message_indexes(c, dst, at)
            at = dst.tell()
            chunks.append((c, start, offsets, at))
        else:
            _, offset, length = item[:3]
            _copy(src, dst, offset, length)
            if item[0] == "meta":
                metadata.append((at, length, item[3]))
            at += length
    dst.write(_summary(s, at, chunks, metadata))


def _orig_name(mcap_path: Path) -> Path:
    orig = mcap_path.with_name(mcap_path.name + ".orig")
    k = 1
    while orig.exists():
        orig = mcap_path.with_name(f"{mcap_path.name}.orig.{k}")
        k += 1
    return orig


def repair(path: str | Path, in_place: bool = False) -> dict:
    """Repair the bag directory ``path`` (see the module docstring); returns what was kept:
    ``was_complete``, ``chunks``, ``messages`` (per topic), ``bytes_dropped``, ``dropped`` (offset,
    bytes, why), ``original`` (the untouched original, or None) and ``repaired`` (the bag's file)."""
    path = Path(path)
    files = sorted(path.glob("*.mcap")) if path.is_dir() else []
    if not files:
        raise VkdError(f"{path} is not a bag directory with an .mcap file", "pass the directory given to vkd record --out")
    if len(files) > 1:
        raise VkdError(f"{path} holds {len(files)} .mcap files ({', '.join(f.name for f in files[:4])}); a KD bag has "
                       "exactly one", "move the extra files out of the bag directory, then repair it")
    mcap_path = files[0]
    with open(mcap_path, "rb") as f:
        s = scan(f, mcap_path)
    topics = {cid: topic for cid, (topic, _) in s.channels.items()}
    counts: dict[str, int] = {}
    for cid, n in s.counts.items():
        counts[topics.get(cid, str(cid))] = counts.get(topics.get(cid, str(cid)), 0) + n
    for c in s.chunks:
        for cid, n in c.channel_counts.items():
            counts[topics.get(cid, str(cid))] = counts.get(topics.get(cid, str(cid)), 0) + n
    times = list(s.times) + [t for c in s.chunks if c.channel_counts for t in (c.start_time, c.end_time)]
    original = None
    if not s.finished:
        tail_only = all(offset >= s.cut for offset, _, _ in s.dropped)
        if in_place and tail_only:
            chunks = [(c, c.start, c.index_offsets, c.end) for c in s.chunks]
            metadata = [(offset, length, name) for offset, length, name, _ in s.metadata]
            with open(mcap_path, "r+b") as f:
                f.truncate(s.cut)
                f.seek(s.cut)
                f.write(_summary(s, s.cut, chunks, metadata))
        else:
            original = _orig_name(mcap_path)
            os.rename(mcap_path, original)
            try:
                with open(original, "rb") as src, open(mcap_path, "xb") as dst:
                    _write_repaired(s, src, dst)
            except BaseException:
                mcap_path.unlink(missing_ok=True)
                os.rename(original, mcap_path)
                raise
    provenance_file = path / "vkd_provenance.json"
    provenance = {}
    if provenance_file.is_file():
        try:
            provenance = flat_provenance(json.loads(provenance_file.read_text()))
        except (ValueError, AttributeError):
            provenance = {}
    if not provenance:
        provenance = next((m for _, _, name, m in s.metadata if name == "vkd"), {})
    try:
        read_metadata(path)
        metadata_ok = True
    except VkdError:
        metadata_ok = False  # missing or damaged: written anew
    if not s.finished or not metadata_ok:
        known = {t: n for t, n in counts.items() if t in rosbag2_topics()}
        meta = rosbag2_metadata(path, known, min(times) if times else 0, max(times) if times else 0, provenance)
        meta["rosbag2_bagfile_information"]["relative_file_paths"] = [mcap_path.name]
        meta["rosbag2_bagfile_information"]["files"][0]["path"] = mcap_path.name
        write_metadata_yaml(path, meta)
    return {"path": str(path), "was_complete": s.finished, "metadata_rewritten": not s.finished or not metadata_ok,
            "bytes_dropped": sum(n for _, n, _ in s.dropped),
            "dropped": list(s.dropped), "chunks": len(s.chunks), "messages": counts,
            "original": str(original) if original else None, "repaired": str(mcap_path)}


def rosbag2_topics() -> tuple[str, ...]:
    from vkd_train.bags import schema as bf

    return tuple(bf.TYPES)
