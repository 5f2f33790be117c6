"""KD datasets from bags: ``vkd_train.bags.dataset.load(paths, budget=N, seed=S)``.

Returns a :class:`KDDataset` with features [N, 512] float32, teacher logits [N, A] float32, teacher
actions [N] int64, episode ids [N] int64 (unique across the bags), rewards, terminated, truncated and
the step stamps, in stamp order within each episode.

**Alignment.** The parts of a step are joined by their bag time stamp, never by position: every
step stamp must have exactly one features, one action and one transition message, and the action's
and transition's header stamps must equal it; each episode's steps must run t = 0, 1, 2, ...
without a gap. Anything else raises :class:`DatasetError` naming the bag, topic and stamp.

**Budget.** ``budget=N`` selects whole episodes: the episodes of all bags are put in a random order
drawn from ``seed``, and an episode is taken if it still fits in the remaining budget; the result
has at most N steps (if not even one episode fits, the first one is cut to N steps, with a
warning). ``budget=None`` takes everything; ``budget <= 0`` is refused.

**Readers.** ``reader="fast"`` (default) reads the CDR payloads straight out of the MCAP chunks:
only chunks that hold the feature-level topics are decompressed (the recorder writes images into
chunks of their own; a chunk without message indexes is always read), and the records of each
chunk are walked one by one, every offset and length checked against the chunk. The CDR of one
payload per distinct layout is decoded field by field (encapsulation and endianness, string and
sequence lengths, all bounds-checked); payloads proven to share that layout (same length, same
bytes wherever a byte decides the layout) are sliced with numpy, the others decoded on their own,
so records of varying size (Image frame ids ``vkd/acrobot/0/9``, ``.../10``) read correctly.
``reader="rosbags"`` deserialises every message with rosbags' ``AnyReader``, after the same chunk
checks; tests check both give identical arrays.

**Trust.** Every structural fault of a file (a record overrunning its chunk, a bad length, a CRC
mismatch, an unknown compression, a chunk inflating to more or less than it declares, a payload
that is not the KD layout) raises :class:`DatasetError` naming the bag, topic and offset. A chunk
is never inflated beyond its declared uncompressed size, nor beyond :data:`MAX_CHUNK_BYTES`.
"""
from __future__ import annotations

import hashlib
import os
import struct
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vkd_env.errors import VkdError
from vkd_train.bags import schema as bf

FEATURE_DIM = 512


class DatasetError(VkdError):
    pass


@dataclass
class BagArrays:
    """The feature-level parts of one bag, one row per step, sorted by stamp."""

    path: str
    stamps: np.ndarray
    features: np.ndarray
    logits: np.ndarray
    actions: np.ndarray
    transitions: np.ndarray  # [N, 5]: reward, terminated, truncated, episode, t
    sha256: str = ""


@dataclass
class KDDataset:
    features: np.ndarray
    logits: np.ndarray
    actions: np.ndarray
    episode_ids: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    stamps: np.ndarray
    sources: list[dict] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def n_actions(self) -> int:
        return self.logits.shape[1]

    @property
    def n_episodes(self) -> int:
        return len(np.unique(self.episode_ids))

    def sha256(self) -> str:
        h = hashlib.sha256()
        for a in (self.features, self.logits, self.actions, self.episode_ids):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()


def _mcap_file(path: Path) -> Path:
    if path.is_file() and path.suffix == ".mcap":
        return path
    files = sorted(path.glob("*.mcap")) if path.is_dir() else []
    if not files:
        raise DatasetError(f"{path} is not a bag (no .mcap file)", "pass a bag directory written by `vkd record`")
    if len(files) > 1:  # a KD bag is one file; reading one of several would silently drop the rest
        raise DatasetError(f"{path} holds {len(files)} .mcap files ({', '.join(f.name for f in files[:4])}); a KD bag "
                           "has exactly one", "move the extra files out (a repaired bag's original is kept as .orig)")
    return files[0]


# ----------------------------------------------------------------------------- MCAP record layout
# https://mcap.dev/spec: every record is opcode (uint8), length (uint64 of what follows), then its fields.
RECORD = struct.Struct("<BQ")
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MINDEX = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07
OP_CHUNK_INDEX, OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 0x08, 0x09, 0x0C, 0x0F
MAGIC = b"\x89MCAP0\r\n"
# Message: channel id, sequence, log time, publish time, then the payload (the rest of the record)
MESSAGE = struct.Struct("<HIQQ")
MESSAGE_DATA = RECORD.size + MESSAGE.size  # 31: where a message record's payload starts
# Chunk: message start time, message end time, uncompressed size, uncompressed crc32, then
# compression (string: uint32 length + bytes) and records (uint64 length + bytes)
CHUNK = struct.Struct("<QQQI")
# Message index: channel id, then records (uint32 byte length + (log time, offset) uint64 pairs)
MINDEX = struct.Struct("<HI")
U16, U32, U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
MIN_CHUNK_RECORD = RECORD.size + CHUNK.size + U32.size + U64.size

#: The most bytes one chunk may decompress to (and the largest record read into memory), whatever
#: the file declares: a chunk that claims more is refused, never inflated.
MAX_CHUNK_BYTES = 256 * 1024 * 1024
#: The most bytes all chunks of one file read together may decompress to, as a multiple of the file's
#: size (plus one chunk ceiling): a real KD bag inflates ~20x (frames ~86x, features ~1.8x), so a file
#: of small chunks that each declare a large size is refused before memory runs out.
MAX_INFLATE_RATIO = 200
COMPRESSIONS = ("", "zstd", "lz4")


def _fault(path, topic, where, problem, fix="the file is damaged or not a vkd KD bag; re-record it, "
                                             "or run `vkd bag repair` on a killed recording") -> DatasetError:
    return DatasetError(f"{path}: {topic}: {problem} ({where})", fix)


def decompress_chunk(raw, compression: str, size: int, crc: int, where: str, path="", topic="chunk") -> bytes:
    """The records of one chunk, exactly ``size`` bytes and at most :data:`MAX_CHUNK_BYTES`: the
    frame's declared content size is checked before anything is inflated, and the output is
    streamed with a limit, so a compression bomb costs at most ``size`` + 1 bytes."""
    if compression not in COMPRESSIONS:
        raise _fault(path, topic, where, f"unknown chunk compression {compression!r} (readable: '', 'zstd', 'lz4')")
    if size > MAX_CHUNK_BYTES:
        raise _fault(path, topic, where, f"chunk declares {size} uncompressed bytes, more than the "
                                         f"{MAX_CHUNK_BYTES}-byte ceiling (MAX_CHUNK_BYTES)")
    if compression == "":
        if len(raw) != size:
            raise _fault(path, topic, where, f"uncompressed chunk holds {len(raw)} bytes, declares {size}")
        data = bytes(raw)
    elif compression == "zstd":
        import zstandard

        try:
            declared = zstandard.frame_content_size(raw)
        except zstandard.ZstdError as error:
            raise _fault(path, topic, where, f"not a zstd frame ({error})") from None
        if declared != -1 and declared != size:  # -1: the frame does not say
            raise _fault(path, topic, where, f"zstd frame declares {declared} bytes, the chunk {size}")
        pieces, got = [], 0
        try:
            reader = zstandard.ZstdDecompressor().stream_reader(raw, read_across_frames=True)
            while got <= size:
                piece = reader.read(size + 1 - got)
                if not piece:
                    break
                pieces.append(piece)
                got += len(piece)
        except zstandard.ZstdError as error:
            raise _fault(path, topic, where, f"zstd data is corrupt ({error})") from None
        if got != size:
            raise _fault(path, topic, where, f"zstd data inflates to {f'more than {size}' if got > size else got} "
                                             f"bytes, the chunk declares {size}")
        data = b"".join(pieces)
    else:
        import lz4.frame

        try:
            declared = lz4.frame.get_frame_info(bytes(raw[:64]))["content_size"]
            if declared and declared != size:  # 0: the frame does not say
                raise _fault(path, topic, where, f"lz4 frame declares {declared} bytes, the chunk {size}")
            d = lz4.frame.LZ4FrameDecompressor()
            data = d.decompress(bytes(raw), max_length=size + 1)
            complete = d.eof and not d.unused_data
        except (RuntimeError, ValueError, KeyError, TypeError) as error:  # lz4's ways of saying "corrupt"
            raise _fault(path, topic, where, f"lz4 data is corrupt ({error})") from None
        if len(data) != size or not complete:
            raise _fault(path, topic, where, f"lz4 data inflates to "
                                             f"{f'more than {size}' if len(data) > size else len(data)} bytes"
                                             f"{'' if complete else ' (an unfinished frame)'}, the chunk declares {size}")
    if crc and zlib.crc32(data) != crc:
        raise _fault(path, topic, where, "chunk CRC mismatch: its records are damaged")
    return data


def parse_chunk(record, where: str, path="", topic="chunk") -> tuple[int, int, int, int, str, memoryview]:
    """A chunk record (opcode and length included): its start and end times, uncompressed size and
    crc, compression and compressed records, every length checked against the record."""
    record = memoryview(record)
    if len(record) < MIN_CHUNK_RECORD:
        raise _fault(path, topic, where, f"chunk record of {len(record)} bytes is too short")
    op, length = RECORD.unpack_from(record, 0)
    if op != OP_CHUNK or length != len(record) - RECORD.size:
        raise _fault(path, topic, where, f"no chunk record here (opcode {op:#04x}, length {length})")
    t0, t1, usize, crc = CHUNK.unpack_from(record, RECORD.size)
    at = RECORD.size + CHUNK.size
    (clen,) = U32.unpack_from(record, at)
    at += U32.size
    if clen > len(record) - at - U64.size:
        raise _fault(path, topic, where, f"chunk compression name of {clen} bytes overruns the record")
    try:
        compression = bytes(record[at:at + clen]).decode("ascii")
    except UnicodeDecodeError:
        raise _fault(path, topic, where, "chunk compression name is not ASCII") from None
    at += clen
    (rlen,) = U64.unpack_from(record, at)
    at += U64.size
    if rlen > len(record) - at:
        raise _fault(path, topic, where, f"chunk records of {rlen} bytes overrun the record ({len(record) - at} left)")
    return t0, t1, usize, crc, compression, record[at:at + rlen]


def scan_records(data, where: str, path="", topic="chunk"):
    """Yield (offset, opcode, length) of every record in a chunk's records, each proven complete."""
    pos, n = 0, len(data)
    while pos < n:
        if pos + RECORD.size > n:
            raise _fault(path, topic, f"{where}, record at {pos}", f"{n - pos} stray bytes after the last record")
        op, length = RECORD.unpack_from(data, pos)
        if length > n - pos - RECORD.size:
            raise _fault(path, topic, f"{where}, record at {pos}",
                         f"record (opcode {op:#04x}) of {length} bytes overruns its chunk ({n - pos - RECORD.size} left)")
        if op == OP_MESSAGE and length < MESSAGE.size:
            raise _fault(path, topic, f"{where}, record at {pos}", f"message record of {length} bytes is too short")
        yield pos, op, length
        pos += RECORD.size + length


# ----------------------------------------------------------------------------- CDR payloads
class _Cdr:
    """A bounds-checked CDR (XCDR1, plain) decoder over ``data[start:end]`` that notes where each
    field lies: ``fields`` name -> (offset in the payload, count, numpy dtype) and ``values``, the
    byte ranges whose content does not change the layout (stamps, numbers, ignored strings)."""

    def __init__(self, data, start: int, end: int, fail):
        self.d, self.start, self.end, self.fail = data, start, end, fail
        if end - start < 4:
            raise fail(f"payload of {end - start} bytes has no CDR encapsulation header")
        kind, endian = data[start], data[start + 1]
        if kind != 0 or endian not in (0, 1):
            raise fail(f"CDR encapsulation {kind:02x} {endian:02x}: only plain CDR is read "
                       "(00 00 big-endian, 00 01 little-endian)")
        self.e = "<" if endian == 1 else ">"
        self.base = self.pos = start + 4
        self.values: list[tuple[int, int]] = []
        self.fields: dict[str, tuple[int, int, str]] = {}

    def _take(self, n: int, what: str) -> int:
        if n < 0 or n > self.end - self.pos:
            raise self.fail(f"{what} needs {n} bytes at payload byte {self.pos - self.start}, "
                            f"{self.end - self.pos} left")
        at = self.pos
        self.pos += n
        return at

    def _align(self, n: int) -> None:
        self.pos += -(self.pos - self.base) % n

    def scalar(self, code: str, what: str, name: str | None = None):
        size = int(code[1])
        self._align(size)
        at = self._take(size, what)
        if name:
            self.fields[name] = (at - self.start, 1, self.e + code)
            self.values.append((at - self.start, at - self.start + size))
        return struct.unpack_from(self.e + {"u4": "I", "i4": "i", "u1": "B"}[code], self.d, at)[0]

    def count(self, what: str, min_item: int) -> int:
        n = self.scalar("u4", f"{what} count")
        if n * min_item > self.end - self.pos:
            raise self.fail(f"{what} count {n} overruns the payload ({self.end - self.pos} bytes left)")
        return n

    def string(self, what: str, value: bool = False) -> str:
        n = self.scalar("u4", f"{what} length")
        at = self._take(n, what)
        if n == 0 or self.d[at + n - 1] != 0:
            raise self.fail(f"{what} is not a NUL-terminated CDR string")
        if value:
            self.values.append((at - self.start, at + n - self.start))
            return ""
        try:
            return bytes(self.d[at:at + n - 1]).decode("utf-8")
        except UnicodeDecodeError:
            raise self.fail(f"{what} is not UTF-8") from None

    def array(self, code: str, n: int, what: str, name: str | None = None) -> None:
        size = int(code[1])
        if n:
            self._align(size)
        at = self._take(n * size, what)
        self.values.append((at - self.start, at - self.start + n * size))
        if name:
            self.fields[name] = (at - self.start, n, self.e + code)

    def header(self) -> None:
        self.scalar("i4", "header.stamp.sec", "sec")
        self.scalar("u4", "header.stamp.nanosec", "nanosec")
        self.string("header.frame_id", value=True)

    def finish(self) -> "_Cdr":
        if self.end - self.pos > 3:  # at most alignment padding may follow (as rosbags allows)
            raise self.fail(f"{self.end - self.pos} bytes after the end of the message")
        self.values.append((self.pos - self.start, self.end - self.start))
        return self


def _parse_features(c: _Cdr) -> _Cdr:
    for k in range(c.count("layout.dim", 12)):
        c.string(f"layout.dim[{k}].label", value=True)
        c.scalar("u4", "layout.dim.size")
        c.scalar("u4", "layout.dim.stride")
    c.scalar("u4", "layout.data_offset")
    n = c.count("data", 4)
    if n != FEATURE_DIM:
        raise c.fail(f"holds {n} floats, not {FEATURE_DIM}")
    c.array("f4", n, "data", "data")
    return c.finish()


def _parse_action(c: _Cdr) -> _Cdr:
    c.header()
    n = c.count("axes", 4)
    if n == 0:
        raise c.fail("no logits (axes is empty)")
    c.array("f4", n, "axes", "axes")
    n = c.count("buttons", 4)
    if n != 1:
        raise c.fail(f"{n} buttons, not exactly one (the action)")
    c.array("i4", n, "buttons", "buttons")
    return c.finish()


def _parse_transition(c: _Cdr) -> _Cdr:
    c.header()
    names = [c.string(f"name[{k}]") for k in range(c.count("name", 5))]
    if names != bf.TRANSITION_FIELDS:
        raise c.fail(f"names {names}, expected {bf.TRANSITION_FIELDS}")
    n = c.count("position", 8)
    if n != len(bf.TRANSITION_FIELDS):
        raise c.fail(f"{n} positions for {len(bf.TRANSITION_FIELDS)} names")
    c.array("f8", n, "position", "position")
    c.array("f8", c.count("velocity", 8), "velocity")
    c.array("f8", c.count("effort", 8), "effort")
    return c.finish()


OBS_SHAPE = (4, 84, 84)  # channels (stacked frames), height, width


def _parse_image(c: _Cdr) -> _Cdr:
    c.header()
    height, width = c.scalar("u4", "height"), c.scalar("u4", "width")
    encoding = c.string("encoding")
    c.scalar("u1", "is_bigendian")
    step = c.scalar("u4", "step")
    n = c.count("data", 1)
    channels, h, w = OBS_SHAPE
    if (height, width, encoding, step, n) != (h, w, "8UC4", w * channels, h * w * channels):
        raise c.fail(f"a {height}x{width} {encoding!r} image (step {step}, {n} bytes), expected {h}x{w} '8UC4' "
                     f"(step {w * channels}, {h * w * channels} bytes)")
    c.array("u1", n, "data", "data")
    return c.finish()


_PARSERS = {bf.FEATURES: _parse_features, bf.ACTION: _parse_action, bf.TRANSITION: _parse_transition,
            bf.OBS: _parse_image}


def _take(buf: np.ndarray, starts: np.ndarray, nbytes: int, fail) -> np.ndarray:
    """Copy ``nbytes`` at each start into an [n, nbytes] matrix, every range checked against the
    buffer first: a strided view when the starts are evenly spaced, else a gather."""
    n = len(starts)
    if n == 0 or nbytes == 0:
        return np.zeros((n, nbytes), np.uint8)
    if int(starts.min()) < 0 or int(starts.max()) + nbytes > len(buf):
        raise fail("a field lies outside its chunk")
    if n == 1:
        return buf[int(starts[0]):int(starts[0]) + nbytes][None].copy()
    steps = np.diff(starts)
    if steps[0] > 0 and np.all(steps == steps[0]):  # spans buf[starts[0]: starts[-1] + nbytes], checked above
        view = np.lib.stride_tricks.as_strided(buf[int(starts[0]):], shape=(n, nbytes), strides=(int(steps[0]), 1))
        return view.copy()
    if nbytes > 256:
        out = np.empty((n, nbytes), np.uint8)
        for i, s in enumerate(starts.tolist()):
            out[i] = buf[s:s + nbytes]
        return out
    return buf[(starts[:, None] + np.arange(nbytes)).ravel()].reshape(n, nbytes)


def _decode_rows(path, topic, buf, starts, lengths, where) -> dict[str, np.ndarray]:
    """Decode the payloads ``buf[starts[i]: starts[i] + lengths[i]]`` of one topic into field
    arrays. One payload per distinct layout is parsed in Python; the others are proven to share
    its layout (same length, same bytes wherever a byte decides the layout) and sliced with numpy;
    any that do not are parsed on their own."""
    parse = _PARSERS[topic]
    n = len(starts)
    out: dict[str, np.ndarray] = {}
    todo = np.arange(n)
    rounds = 0
    while len(todo):
        rep = int(todo[0])
        s0, l0 = int(starts[rep]), int(lengths[rep])
        c = parse(_Cdr(buf, s0, s0 + l0, lambda problem, r=rep: _fault(path, topic, where(r), problem)))
        same = todo[lengths[todo] == l0] if rounds < 16 else todo[:1]
        mask = np.ones(l0, bool)
        for a, b in c.values:
            mask[a:b] = False
        cols = np.flatnonzero(mask)
        if int(starts[same].min()) < 0 or int(starts[same].max()) + l0 > len(buf):
            raise _fault(path, topic, where(rep), "a payload lies outside its chunk")
        if len(same) > 1 and len(cols):
            structural = buf[starts[same][:, None] + cols[None, :]]
            same = same[np.all(structural == structural[0], axis=1)]
        for name, (rel, count, dtype) in c.fields.items():
            size = np.dtype(dtype).itemsize
            raw = _take(buf, starts[same] + rel, count * size, lambda p: _fault(path, topic, where(rep), p))
            arr = raw.view(dtype).reshape(len(same), count).astype(np.dtype(dtype).newbyteorder("="), copy=False)
            if name not in out and len(same) == n:
                out[name] = arr
                continue
            if name not in out:
                out[name] = np.zeros((n, count), arr.dtype)
            elif out[name].shape[1] != count:
                raise _fault(path, topic, where(rep), f"{name} has {count} values here, {out[name].shape[1]} before")
            out[name][same] = arr
        todo = np.setdiff1d(todo, same, assume_unique=True)
        rounds += 1
    return out


# ----------------------------------------------------------------------------- fast reader
def _summary(path: Path, f, file_size: int):
    from mcap.reader import make_reader

    try:
        summary = make_reader(f).get_summary()
        reason = "no chunk index"
    except Exception as error:  # noqa: BLE001 - a damaged file surfaces in many ways in the mcap library
        summary, reason = None, f"{type(error).__name__}: {error}"
    if summary is None or not summary.chunk_indexes:
        raise DatasetError(f"{path} has no readable summary ({reason})",
                           f"a killed recording? run `vkd bag repair {path}` first")
    return summary


def _chunk_data(path: Path, f, file_size: int, ci, topic: str) -> bytes:
    start, length = ci.chunk_start_offset, ci.chunk_length
    where = f"chunk at file offset {start}"
    if not (0 <= start < file_size and MIN_CHUNK_RECORD <= length <= file_size - start):
        raise _fault(path, topic, where, f"chunk index points at {length} bytes outside the {file_size}-byte file")
    if length > MAX_CHUNK_BYTES + MIN_CHUNK_RECORD + 1024:
        raise _fault(path, topic, where, f"chunk of {length} bytes exceeds the {MAX_CHUNK_BYTES}-byte ceiling")
    f.seek(start)
    record = f.read(length)
    if len(record) != length:
        raise _fault(path, topic, where, "the file ends inside the chunk")
    _t0, _t1, usize, crc, compression, raw = parse_chunk(record, where, path, topic)
    return decompress_chunk(raw, compression, usize, crc, where, path, topic)


def _read_fast(path: Path, wanted=(bf.FEATURES, bf.ACTION, bf.TRANSITION)) -> dict[str, dict[str, np.ndarray]]:
    """For each wanted topic: its decoded fields (``stamps`` = log times), sorted by stamp."""
    mcap = _mcap_file(path)
    label = ", ".join(wanted)
    datas, base = [], 0
    rows: dict[str, list] = {t: [] for t in wanted}  # (log time, payload start, payload length, chunk, record)
    chunk_at: list[int] = []
    with open(mcap, "rb") as f:
        file_size = os.fstat(f.fileno()).st_size
        summary = _summary(path, f, file_size)
        channels = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in wanted}
        budget = MAX_INFLATE_RATIO * file_size + MAX_CHUNK_BYTES
        for ci in summary.chunk_indexes:
            if ci.message_index_offsets and not any(cid in channels for cid in ci.message_index_offsets):
                continue  # an image chunk (by its message indexes): never decompressed
            if base + ci.uncompressed_size > budget:
                raise _fault(path, label, f"chunk at file offset {ci.chunk_start_offset}",
                             f"its chunks declare more than {budget} decompressed bytes in all, over "
                             f"{MAX_INFLATE_RATIO}x the {file_size}-byte file (MAX_INFLATE_RATIO): a decompression bomb")
            data = _chunk_data(path, f, file_size, ci, label)
            where = f"chunk at file offset {ci.chunk_start_offset}"
            k = len(chunk_at)
            chunk_at.append(ci.chunk_start_offset)
            # the loop of scan_records, inlined (it runs once per message): every record proven
            # to lie inside the chunk before any field of it is read
            pos, end, n = 0, 0, len(data)
            unpack_record, unpack_message, lists = RECORD.unpack_from, MESSAGE.unpack_from, {}
            for cid, topic in channels.items():
                lists[cid] = rows[topic]
            while pos < n:
                if pos + RECORD.size > n:
                    raise _fault(path, label, f"{where}, record at {pos}", f"{n - pos} stray bytes after the last record")
                op, length = unpack_record(data, pos)
                end = pos + RECORD.size + length
                if end > n:
                    raise _fault(path, label, f"{where}, record at {pos}", f"record (opcode {op:#04x}) of {length} "
                                 f"bytes overruns its chunk ({n - pos - RECORD.size} left)")
                if op == OP_MESSAGE:
                    if length < MESSAGE.size:
                        raise _fault(path, label, f"{where}, record at {pos}", f"message record of {length} bytes is too short")
                    cid, _seq, log_time, _pub = unpack_message(data, pos + RECORD.size)
                    found = lists.get(cid)
                    if found is not None:
                        found.append((log_time, base + pos + MESSAGE_DATA, length - MESSAGE.size, k, pos))
                pos = end
            datas.append(data)
            base += len(data)
        stats = summary.statistics.channel_message_counts if summary.statistics else {}
    buf = np.frombuffer(b"".join(datas), dtype=np.uint8)
    merged = {}
    for topic in wanted:
        found = rows[topic]
        if not found:
            raise DatasetError(f"{path} has no {topic} messages", "record it with `vkd record` (a KD bag)")
        expected = sum(stats.get(cid, 0) for cid, t in channels.items() if t == topic)
        if stats and expected != len(found):
            raise DatasetError(f"{path}: {topic}: the chunks hold {len(found)} messages, the statistics {expected}",
                               f"the summary does not match the data; run `vkd bag repair {path}`")
        table = np.array(found, dtype=np.uint64)
        stamps = table[:, 0].view(np.int64)
        starts, lengths = table[:, 1].astype(np.int64), table[:, 2].astype(np.int64)

        def where(i, table=table):
            return f"chunk at file offset {chunk_at[int(table[i, 3])]}, message record at {int(table[i, 4])}"

        fields = _decode_rows(path, topic, buf, starts, lengths, where)
        order = np.argsort(stamps, kind="stable")
        merged[topic] = {"stamps": stamps[order], **{k: v[order] for k, v in fields.items()}}
    return merged


def _stamp(fields: dict) -> np.ndarray:
    return fields["sec"].ravel().astype(np.int64) * 1_000_000_000 + fields["nanosec"].ravel().astype(np.int64)


def _decode_fast(path: Path, parts: dict) -> BagArrays:
    f, a, t = parts[bf.FEATURES], parts[bf.ACTION], parts[bf.TRANSITION]
    _check_alignment(path, f["stamps"], a["stamps"], t["stamps"], _stamp(a), _stamp(t))
    return BagArrays(str(path), f["stamps"], f["data"].astype(np.float32), a["axes"].astype(np.float32),
                     a["buttons"][:, 0].astype(np.int64), t["position"].astype(np.float64))


def _check_alignment(path, f_stamps, a_stamps, t_stamps, a_header, t_header) -> None:
    for name, stamps in ((bf.FEATURES, f_stamps), (bf.ACTION, a_stamps), (bf.TRANSITION, t_stamps)):
        dup = stamps[1:][np.diff(stamps) == 0]
        if len(dup):
            raise DatasetError(f"{path}: two {name} messages at stamp {int(dup[0])}", "the bag is not a vkd KD bag")
    for name, stamps in ((bf.ACTION, a_stamps), (bf.TRANSITION, t_stamps)):
        if len(stamps) != len(f_stamps) or not np.array_equal(stamps, f_stamps):
            missing = np.setxor1d(stamps, f_stamps)
            raise DatasetError(f"{path}: step parts misaligned: {name} and {bf.FEATURES} differ at "
                               f"{len(missing)} stamps (first {int(missing[0]) if len(missing) else '?'})",
                               "every step needs its features, action and transition under one stamp; re-record")
    for name, header, stamps in ((bf.ACTION, a_header, a_stamps), (bf.TRANSITION, t_header, t_stamps)):
        bad = np.flatnonzero(header != stamps)
        if len(bad):
            raise DatasetError(f"{path}: {name} header stamp {int(header[bad[0]])} logged at {int(stamps[bad[0]])}",
                               "the message belongs to another step; re-record")


# ----------------------------------------------------------------------------- rosbags reader
def _check_chunks(path: Path) -> None:
    """Before rosbags inflates anything: every chunk the summary lists must decompress, within its
    declared size and the ceiling, to records with a valid CRC (rosbags' own decompression has no limit)."""
    with open(_mcap_file(path), "rb") as f:
        file_size = os.fstat(f.fileno()).st_size
        for ci in _summary(path, f, file_size).chunk_indexes:
            _chunk_data(path, f, file_size, ci, "chunk")


def _read_rosbags(path: Path) -> BagArrays:
    from rosbags.highlevel import AnyReader

    _check_chunks(path)
    topics = (bf.FEATURES, bf.ACTION, bf.TRANSITION)
    rows: dict[str, list] = {t: [] for t in topics}
    topic, stamp = "the bag", None
    try:
        with AnyReader([path], default_typestore=bf.typestore()) as reader:
            conns = [c for c in reader.connections if c.topic in topics]
            for conn, stamp, raw in reader.messages(connections=conns):
                topic = conn.topic
                if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
                    raise DatasetError(f"{path}: {topic}: CDR encapsulation {bytes(raw[:2]).hex(' ')} at stamp {stamp}: "
                                       "only plain CDR is read (00 00 big-endian, 00 01 little-endian)",
                                       "record with vkd record")
                rows[topic].append((stamp, reader.deserialize(raw, conn.msgtype)))
    except DatasetError:
        raise
    except Exception as error:  # noqa: BLE001 - rosbags and its deserialisers fail in many ways on damaged data
        at = f" at stamp {stamp}" if stamp is not None else ""
        raise DatasetError(f"{path}: {topic}: rosbags cannot read the message{at} ({type(error).__name__}: {error})",
                           "the file is damaged or not a vkd KD bag; re-record it, or try `vkd bag repair`") from None
    for t in topics:
        rows[t].sort(key=lambda r: r[0])
        if not rows[t]:
            raise DatasetError(f"{path} has no {t} messages", "record it with `vkd record` (a KD bag)")
    n_axes = len(rows[bf.ACTION][0][1].axes)
    for t, check in ((bf.FEATURES, lambda m: len(m.data) == FEATURE_DIM),
                     (bf.ACTION, lambda m: len(m.axes) == n_axes and n_axes > 0 and len(m.buttons) == 1),
                     (bf.TRANSITION, lambda m: list(m.name) == bf.TRANSITION_FIELDS
                      and len(m.position) == len(bf.TRANSITION_FIELDS))):
        for s, m in rows[t]:
            if not check(m):
                raise DatasetError(f"{path}: {t}: the message at stamp {s} does not have the KD layout "
                                   f"({FEATURE_DIM} features; {n_axes} logits and one button; names "
                                   f"{bf.TRANSITION_FIELDS} with one position each)", "record with vkd record")
    fs = np.array([s for s, _ in rows[bf.FEATURES]], dtype=np.int64)
    as_ = np.array([s for s, _ in rows[bf.ACTION]], dtype=np.int64)
    ts_ = np.array([s for s, _ in rows[bf.TRANSITION]], dtype=np.int64)
    hdr = lambda m: m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec  # noqa: E731
    _check_alignment(path, fs, as_, ts_, np.array([hdr(m) for _, m in rows[bf.ACTION]], dtype=np.int64),
                     np.array([hdr(m) for _, m in rows[bf.TRANSITION]], dtype=np.int64))
    return BagArrays(str(path), fs,
                     np.stack([np.asarray(m.data, dtype=np.float32) for _, m in rows[bf.FEATURES]]),
                     np.stack([np.asarray(m.axes, dtype=np.float32) for _, m in rows[bf.ACTION]]),
                     np.array([int(m.buttons[0]) for _, m in rows[bf.ACTION]], dtype=np.int64),
                     np.stack([np.asarray(m.position, dtype=np.float64) for _, m in rows[bf.TRANSITION]]))


READERS = ("fast", "rosbags")


def read_bag(path: str | Path, reader: str = "fast") -> BagArrays:
    path = Path(path)
    if reader not in READERS:
        raise DatasetError(f"unknown bag reader {reader!r}", f"use one of {', '.join(READERS)}")
    if not path.exists():
        raise DatasetError(f"{path} does not exist", "pass the bag directory given to `vkd record --out`")
    bag = _decode_fast(path, _read_fast(path)) if reader == "fast" else _read_rosbags(path)
    for name, topic, values in (("features", bf.FEATURES, bag.features), ("logits", bf.ACTION, bag.logits),
                                ("rewards", bf.TRANSITION, bag.transitions[:, :3])):
        finite = np.isfinite(values).all(axis=1)
        if not finite.all():  # a NaN target trains a NaN head that still "succeeds": refuse it here
            k = int(np.flatnonzero(~finite)[0])
            raise DatasetError(f"{path}: {topic}: {name} of the step stamped {int(bag.stamps[k])} are not finite "
                               f"({int((~finite).sum())} steps)", "re-record the bag with a teacher that gives finite outputs")
    h = hashlib.sha256()
    for a in (bag.stamps, bag.features, bag.logits, bag.actions, bag.transitions):
        h.update(np.ascontiguousarray(a).tobytes())
    bag.sha256 = h.hexdigest()
    return bag


def read_observations(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The recorded observations of a KD bag: (stamps [N], uint8 [N, 4, 84, 84]), by stamp. Each
    Image is decoded on its own terms (frame ids, hence record sizes, vary), every field checked."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path} does not exist", "pass the bag directory given to `vkd record --out`")
    obs = _read_fast(path, (bf.OBS,))[bf.OBS]
    channels, h, w = OBS_SHAPE
    frames = obs["data"].reshape(-1, h, w, channels).transpose(0, 3, 1, 2)
    return obs["stamps"], np.ascontiguousarray(frames)


def _episodes(bag: BagArrays) -> list[np.ndarray]:
    """Row indices of each episode, checked to run t = 0, 1, 2, ... without gaps."""
    ep_t = bag.transitions[:, 3:5]
    if not np.all(np.isfinite(ep_t)) or np.any(ep_t < 0) or np.any(ep_t != np.round(ep_t)) or np.any(ep_t > 2**53):
        bad = int(np.flatnonzero(~(np.isfinite(ep_t) & (ep_t >= 0) & (ep_t == np.round(ep_t)) & (ep_t <= 2**53))
                                 .any(axis=1))[0]) if len(ep_t) else 0
        raise DatasetError(f"{bag.path}: {bf.TRANSITION} at stamp {int(bag.stamps[bad])}: episode and t "
                           f"{ep_t[bad].tolist()} are not whole numbers", "the bag is damaged; re-record it")
    ep = ep_t[:, 0].astype(np.int64)
    t = ep_t[:, 1].astype(np.int64)
    out = []
    for e in np.unique(ep):
        rows = np.flatnonzero(ep == e)
        rows = rows[np.argsort(t[rows], kind="stable")]
        if not np.array_equal(t[rows], np.arange(len(rows))):
            gap = int(np.flatnonzero(t[rows] != np.arange(len(rows)))[0])
            raise DatasetError(f"{bag.path}: episode {int(e)} misses step {gap} (has {len(rows)} steps)",
                               "a step part was lost; re-record or repair the bag")
        out.append(rows)
    return out


def load(paths, budget: int | None = None, seed: int = 0, reader: str = "fast") -> KDDataset:
    """Load KD arrays from one or many bags, optionally a seeded budget of whole episodes."""
    if budget is not None and (isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget <= 0):
        raise DatasetError(f"budget={budget!r} is not a positive number of steps", "pass budget=N with N >= 1, or None")
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = list(paths)
    if not paths:
        raise DatasetError("no bags to load", "pass at least one bag directory")
    bags = [read_bag(p, reader) for p in paths]
    n_actions = {b.logits.shape[1] for b in bags}
    if len(n_actions) != 1:
        raise DatasetError(f"the bags have different action counts {sorted(n_actions)}", "load bags of one environment")
    episodes = [(b, rows) for b in bags for rows in _episodes(b)]
    order = np.random.default_rng(seed).permutation(len(episodes)) if budget is not None else np.arange(len(episodes))
    chosen, total = [], 0
    for k in order:
        rows = episodes[k][1]
        if budget is None or total + len(rows) <= budget:
            chosen.append((int(k), rows))
            total += len(rows)
    if budget is not None and not chosen:
        k = int(order[0])
        warnings.warn(f"no whole episode fits budget={budget} (the shortest has "
                      f"{min(len(r) for _, r in episodes)} steps): taking the first {budget} steps of episode {k}",
                      stacklevel=2)
        chosen = [(k, episodes[k][1][:budget])]
    chosen.sort()
    parts = {name: [] for name in ("features", "logits", "actions", "ep", "rew", "term", "trunc", "stamps")}
    for k, rows in chosen:
        b = episodes[k][0]
        parts["features"].append(b.features[rows])
        parts["logits"].append(b.logits[rows])
        parts["actions"].append(b.actions[rows])
        parts["ep"].append(np.full(len(rows), k, dtype=np.int64))
        parts["rew"].append(b.transitions[rows, 0])
        parts["term"].append(b.transitions[rows, 1] > 0.5)
        parts["trunc"].append(b.transitions[rows, 2] > 0.5)
        parts["stamps"].append(b.stamps[rows])
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return KDDataset(cat["features"].astype(np.float32), cat["logits"].astype(np.float32), cat["actions"],
                     cat["ep"], cat["rew"], cat["term"], cat["trunc"], cat["stamps"],
                     [{"path": b.path, "sha256": b.sha256, "steps": len(b.stamps)} for b in bags])
