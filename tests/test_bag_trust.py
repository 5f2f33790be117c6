"""Issue "Trust": the KD bag readers and repair on hostile, damaged and foreign (but valid) MCAP files.

Every bag here is a real MCAP file, written by the project's KDBagWriter, by rosbags, or by the
mcap library; damaged ones are real files with bytes changed.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import struct
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest

from vkd_env.errors import VkdError
from vkd_train.bags import dataset
from vkd_train.bags import schema as bf
from vkd_train.bags.repair import repair
from vkd_train.bags.writer import KDBagWriter

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "bags/samples/acrobot_seed0_3ep"


# ----------------------------------------------------------------------------- helpers
def _image(stamp: int, frame_id: str, value: int, size=(84, 84)) -> bytes:
    ts = bf.typestore()
    h, w = size
    msg = ts.types["sensor_msgs/msg/Image"](header=bf._header(ts, stamp, frame_id), height=h, width=w,
                                            encoding="8UC4", is_bigendian=0, step=w * 4,
                                            data=np.full(h * w * 4, value % 256, np.uint8))
    return bytes(ts.serialize_cdr(msg, bf.TYPES[bf.OBS]))


def _kd_bag(path: Path, steps: int = 20, block: int = 8, compression: str = "zstd", little_endian: bool = True,
            transition=None, frame_ids=None) -> Path:
    """A KD bag: 5-step episodes, features k, logits (0.1, k), action k % 2, images of varying frame id."""
    ts = bf.typestore()
    w = KDBagWriter(path, {"test": True}, block_steps=block, compression=compression)
    for k in range(steps):
        stamp = 1_000 + k
        values = [1.0, float(k % 5 == 4), 0.0, float(k // 5), float(k % 5)]
        if little_endian:
            feats = bf.encode_features(np.full(512, k, np.float32))
            act = bf.encode_action(stamp, np.array([0.1, k], np.float32), k % 2)
            tr = transition(stamp, values) if transition else bf.encode_transition(stamp, values)
        else:
            feats = bytes(ts.serialize_cdr(bf.decode(bf.encode_features(np.full(512, k, np.float32)), bf.FEATURES),
                                           bf.TYPES[bf.FEATURES], little_endian=False))
            act = bytes(ts.serialize_cdr(bf.decode(bf.encode_action(stamp, np.array([0.1, k], np.float32), k % 2),
                                                   bf.ACTION), bf.TYPES[bf.ACTION], little_endian=False))
            tr = bytes(ts.serialize_cdr(bf.decode(bf.encode_transition(stamp, values), bf.TRANSITION),
                                        bf.TYPES[bf.TRANSITION], little_endian=False))
        frame = frame_ids(k) if frame_ids else f"vkd/test/0/{k}"
        w.add_step(stamp, _image(stamp, frame, k), feats, act, tr)
    w.close()
    return path


def _mcap(path: Path) -> Path:
    return next(path.glob("*.mcap"))


def _chunks(path: Path):
    from mcap.reader import make_reader

    with open(_mcap(path), "rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def _messages_by_chunk(path: Path):
    """(topic, log time) of every message, read with the mcap library."""
    from mcap.reader import make_reader

    with open(_mcap(path), "rb") as f:
        return sorted((ch.topic, m.log_time) for _, ch, m in make_reader(f).iter_messages())


def _rewrite_chunk_records(path: Path, pick, edit) -> None:
    """Edit the records of an uncompressed chunk (same length), fixing its CRC, so the damage is
    only in the records: ``pick(chunk_index) -> bool``; ``edit(bytearray of records)``."""
    mcap = _mcap(path)
    buf = bytearray(mcap.read_bytes())
    for ci in _chunks(path):
        if not pick(ci):
            continue
        at = ci.chunk_start_offset + dataset.RECORD.size
        _t0, _t1, usize, _crc = dataset.CHUNK.unpack_from(buf, at)
        (clen,) = struct.unpack_from("<I", buf, at + dataset.CHUNK.size)
        assert bytes(buf[at + 32: at + 32 + clen]) == b""  # compression "none"
        start = at + dataset.CHUNK.size + 4 + clen + 8
        records = bytearray(buf[start:start + usize])
        edit(records)
        assert len(records) == usize
        buf[start:start + usize] = records
        struct.pack_into("<I", buf, at + 24, zlib.crc32(records))
        break
    mcap.write_bytes(bytes(buf))


def _first_message(records: bytearray, cid: int) -> int:
    pos = 0
    while pos < len(records):
        op, length = dataset.RECORD.unpack_from(records, pos)
        if op == dataset.OP_MESSAGE and struct.unpack_from("<H", records, pos + 9)[0] == cid:
            return pos
        pos += 9 + length
    raise AssertionError("no such message")


def _channel_id(path: Path, topic: str) -> int:
    from mcap.reader import make_reader

    with open(_mcap(path), "rb") as f:
        return next(c for c, ch in make_reader(f).get_summary().channels.items() if ch.topic == topic)


def _features_chunk(path: Path):
    cid = _channel_id(path, bf.FEATURES)
    return lambda ci: cid in ci.message_index_offsets


def _raw_mcap(path: Path, records: bytes, compression: str, usize: int, compressed: bytes, crc: int = 0) -> Path:
    """A one-chunk MCAP built record by record: magic, header, schema, channel (/vkd/features),
    one chunk with the given fields, data end, summary (channel, chunk index), footer."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Schema

    path.mkdir()
    rb = RecordBuilder()
    rb.write(dataset.MAGIC)
    Header(profile="ros2", library="test").write(rb)
    schema = Schema(id=1, name=bf.TYPES[bf.FEATURES], encoding="ros2msg", data=bf.msgdef(bf.TYPES[bf.FEATURES]).encode())
    channel = Channel(id=1, topic=bf.FEATURES, message_encoding="cdr", schema_id=1, metadata={})
    schema.write(rb)
    channel.write(rb)
    chunk_at = rb.count
    Chunk(compression=compression, data=compressed, message_start_time=0, message_end_time=0,
          uncompressed_crc=crc, uncompressed_size=usize).write(rb)
    chunk_len = rb.count - chunk_at
    DataEnd(data_section_crc=0).write(rb)
    summary_at = rb.count
    schema.write(rb)
    channel.write(rb)
    ChunkIndex(message_start_time=0, message_end_time=0, chunk_start_offset=chunk_at, chunk_length=chunk_len,
               message_index_offsets={}, message_index_length=0, compression=compression,
               compressed_size=len(compressed), uncompressed_size=usize).write(rb)
    Footer(summary_start=summary_at, summary_offset_start=0, summary_crc=0).write(rb)
    rb.write(dataset.MAGIC)
    (path / f"{path.name}_0.mcap").write_bytes(bytes(rb.end()))
    return path


def _message_record(cid: int, stamp: int, payload: bytes) -> bytes:
    return (dataset.RECORD.pack(dataset.OP_MESSAGE, dataset.MESSAGE.size + len(payload))
            + dataset.MESSAGE.pack(cid, 0, stamp, stamp) + payload)


# ----------------------------------------------------------------------------- 3. variable-size records
def test_the_sample_bag_observations_read_like_rosbags_decodes_them():
    """The committed Acrobot bag: frame ids vkd/acrobot/0/9 and .../10 differ in length."""
    from rosbags.highlevel import AnyReader

    stamps, frames = dataset.read_observations(SAMPLE)
    with AnyReader([SAMPLE], default_typestore=bf.typestore()) as r:
        conns = [c for c in r.connections if c.topic == bf.OBS]
        msgs = [(t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages(connections=conns)]
    assert len({len(m.header.frame_id) for _, m in msgs}) > 1  # the records really differ in size
    np.testing.assert_array_equal(stamps, [t for t, _ in msgs])
    ref = np.stack([np.frombuffer(bytes(m.data), np.uint8).reshape(84, 84, 4).transpose(2, 0, 1) for _, m in msgs])
    np.testing.assert_array_equal(frames, ref)
    fast, slow = dataset.read_bag(SAMPLE, "fast"), dataset.read_bag(SAMPLE, "rosbags")
    assert fast.sha256 == slow.sha256 and np.array_equal(fast.stamps, stamps)


def test_an_image_topic_written_by_rosbags_with_varying_frame_ids_reads_correctly(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = bf.typestore()
    out = tmp_path / "rb"
    ids = ["a", "bb/10", "", "vkd/acrobot/0/123456", "x" * 37, "vkd/acrobot/0/9", "vkd/acrobot/0/10"] * 3
    expect = []
    with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection(bf.OBS, bf.TYPES[bf.OBS], typestore=ts)
        for k, frame_id in enumerate(ids):
            w.write(conn, 500 + k, _image(500 + k, frame_id, 3 * k))
            expect.append(np.full((4, 84, 84), (3 * k) % 256, np.uint8))
    stamps, frames = dataset.read_observations(out)
    np.testing.assert_array_equal(stamps, 500 + np.arange(len(ids)))
    np.testing.assert_array_equal(frames, np.stack(expect))


def test_an_image_of_the_wrong_size_is_refused_by_name(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    out = tmp_path / "rb"
    with Writer(out, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection(bf.OBS, bf.TYPES[bf.OBS], typestore=bf.typestore())
        w.write(conn, 1, _image(1, "a", 1))
        w.write(conn, 2, _image(2, "b", 1, size=(80, 84)))
    with pytest.raises(dataset.DatasetError, match=r"/vkd/observation.*80x84.*offset"):
        dataset.read_observations(out)


def test_a_kd_bag_with_varying_frame_ids_replays_and_reads_with_both_readers(tmp_path):
    bag = _kd_bag(tmp_path / "b", 23, frame_ids=lambda k: "f" * (k % 7))
    stamps, frames = dataset.read_observations(bag)
    assert frames.shape == (23, 4, 84, 84) and np.array_equal(frames[:, 0, 0, 0], np.arange(23) % 256)
    fast, slow = dataset.read_bag(bag, "fast"), dataset.read_bag(bag, "rosbags")
    for name in ("stamps", "features", "logits", "actions", "transitions"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name))
    np.testing.assert_array_equal(fast.stamps, stamps)


# ----------------------------------------------------------------------------- 1. bounds
def test_a_message_record_overrunning_its_chunk_is_a_dataset_error(tmp_path):
    bag = _kd_bag(tmp_path / "b", 20, compression="none")
    cid = _channel_id(bag, bf.FEATURES)

    def overrun(records):
        at = _first_message(records, cid)
        struct.pack_into("<Q", records, at + 1, 2**62)

    _rewrite_chunk_records(bag, _features_chunk(bag), overrun)
    for reader in ("fast", "rosbags"):
        with pytest.raises(dataset.DatasetError, match=r"overruns its chunk|rosbags cannot read"):
            dataset.load(bag, reader=reader)
    with pytest.raises(dataset.DatasetError, match=r"/vkd/features.*chunk at file offset \d+, record at \d+"):
        dataset.load(bag)


def test_a_cdr_sequence_length_beyond_the_payload_is_a_dataset_error(tmp_path):
    bag = _kd_bag(tmp_path / "b", 20, compression="none")
    cid = _channel_id(bag, bf.FEATURES)

    def huge_count(records):
        at = _first_message(records, cid) + dataset.MESSAGE_DATA
        payload_len = dataset.RECORD.unpack_from(records, at - dataset.MESSAGE_DATA)[1] - dataset.MESSAGE.size
        count_at = at + payload_len - 4 * 512 - 4  # the data count, just before the floats
        assert struct.unpack_from("<I", records, count_at)[0] == 512
        struct.pack_into("<I", records, count_at, 0x7FFFFFFF)

    _rewrite_chunk_records(bag, _features_chunk(bag), huge_count)
    with pytest.raises(dataset.DatasetError, match=r"/vkd/features.*data count 2147483647 overruns.*offset"):
        dataset.load(bag)
    with pytest.raises(dataset.DatasetError):
        dataset.load(bag, reader="rosbags")


def test_a_lying_chunk_index_is_a_dataset_error(tmp_path):
    bag = _kd_bag(tmp_path / "b", 20)
    mcap = _mcap(bag)
    buf = bytearray(mcap.read_bytes())
    # the first chunk index in the summary: make its chunk_start_offset point past the end
    needle = struct.pack("<Q", _chunks(bag)[0].chunk_start_offset)
    footer_at = len(buf) - 8 - 29
    summary_at = struct.unpack_from("<Q", buf, footer_at + 9)[0]
    at = buf.index(bytes([dataset.OP_CHUNK_INDEX]), summary_at)
    assert buf[at + 9 + 16: at + 9 + 24] == needle
    struct.pack_into("<Q", buf, at + 9 + 16, len(buf) + 10)
    mcap.write_bytes(bytes(buf))
    with pytest.raises(dataset.DatasetError, match="outside the"):
        dataset.load(bag)


# ----------------------------------------------------------------------------- 2. decompression
def _features_payload_records(n: int = 2) -> bytes:
    return b"".join(_message_record(1, 10 + k, bf.encode_features(np.zeros(512, np.float32))) for k in range(n))


def test_a_zstd_bomb_declaring_its_size_is_refused_before_inflating(tmp_path):
    import zstandard

    bomb = zstandard.ZstdCompressor().compress(b"\0" * (64 << 20))  # declares 64 MiB in its frame
    bag = _raw_mcap(tmp_path / "z", b"", "zstd", 4096, bomb)
    with _peak_below(8 << 20), pytest.raises(dataset.DatasetError, match="zstd frame declares 67108864 bytes, the chunk 4096"):
        dataset.read_bag(bag)
    with pytest.raises(dataset.DatasetError, match="declares 67108864"):
        dataset.read_bag(bag, "rosbags")  # checked before rosbags inflates anything


def test_a_zstd_bomb_without_a_declared_size_stops_at_the_chunk_size(tmp_path):
    import zstandard

    bomb = zstandard.ZstdCompressor(write_content_size=False).compress(b"\0" * (64 << 20))
    bag = _raw_mcap(tmp_path / "z", b"", "zstd", 4096, bomb)
    with _peak_below(8 << 20), pytest.raises(dataset.DatasetError, match="inflates to more than 4096 bytes"):
        dataset.read_bag(bag)


@contextlib.contextmanager
def _peak_below(limit: int):
    """Python-heap peak (decompressor output included) while the block runs stays below ``limit``."""
    tracemalloc.start()
    try:
        yield
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < limit, f"peak {peak} bytes"


def test_lz4_is_capped_like_zstd(tmp_path):
    import lz4.frame

    bag = _raw_mcap(tmp_path / "a", b"", "lz4", 4096, lz4.frame.compress(b"\0" * (64 << 20)))
    with _peak_below(8 << 20), pytest.raises(dataset.DatasetError, match="lz4 frame declares 67108864 bytes"):
        dataset.read_bag(bag)
    bag = _raw_mcap(tmp_path / "b", b"", "lz4", 4096, lz4.frame.compress(b"\0" * (64 << 20), store_size=False))
    with _peak_below(8 << 20), pytest.raises(dataset.DatasetError, match="lz4 data inflates to more than 4096"):
        dataset.read_bag(bag)


def test_the_ceiling_and_the_declared_size_are_enforced(tmp_path):
    import zstandard

    records = _features_payload_records()
    big = dataset.MAX_CHUNK_BYTES + 1
    bag = _raw_mcap(tmp_path / "c", records, "zstd", big, zstandard.ZstdCompressor(write_content_size=False).compress(records))
    with pytest.raises(dataset.DatasetError, match=f"{big} uncompressed bytes, more than the {big - 1}-byte ceiling"):
        dataset.read_bag(bag)
    bag = _raw_mcap(tmp_path / "d", records, "zstd", len(records) + 8,
                    zstandard.ZstdCompressor(write_content_size=False).compress(records))
    with pytest.raises(dataset.DatasetError, match=f"inflates to {len(records)} bytes, the chunk declares"):
        dataset.read_bag(bag)
    bag = _raw_mcap(tmp_path / "e", records, "", len(records) - 1, records)
    with pytest.raises(dataset.DatasetError, match="declares"):
        dataset.read_bag(bag)


def test_an_unknown_compression_is_refused_not_read_as_lz4(tmp_path):
    import lz4.frame

    records = _features_payload_records()
    bag = _raw_mcap(tmp_path / "u", records, "brotli", len(records), lz4.frame.compress(records))
    with pytest.raises(dataset.DatasetError, match="unknown chunk compression 'brotli'"):
        dataset.read_bag(bag)


def test_a_chunk_crc_mismatch_is_refused(tmp_path):
    records = _features_payload_records()
    bag = _raw_mcap(tmp_path / "c", records, "", len(records), records, crc=zlib.crc32(records) ^ 1)
    with pytest.raises(dataset.DatasetError, match="CRC mismatch"):
        dataset.read_bag(bag)


# ----------------------------------------------------------------------------- 4. CDR content
def test_big_endian_cdr_is_decoded_like_rosbags_decodes_it(tmp_path):
    le, be = _kd_bag(tmp_path / "le", 20), _kd_bag(tmp_path / "be", 20, little_endian=False)
    raw = bytes(_chunk_payload_sample(be))
    assert raw[:2] == b"\x00\x00"  # really big-endian CDR
    ref = dataset.read_bag(le)
    for reader in ("fast", "rosbags"):
        got = dataset.read_bag(be, reader)
        for name in ("stamps", "features", "logits", "actions", "transitions"):
            np.testing.assert_array_equal(getattr(got, name), getattr(ref, name))


def _chunk_payload_sample(bag: Path) -> bytes:
    from mcap.reader import make_reader

    with open(_mcap(bag), "rb") as f:
        for _, ch, m in make_reader(f).iter_messages():
            if ch.topic == bf.FEATURES:
                return m.data
    raise AssertionError


def test_a_cdr_encapsulation_other_than_plain_cdr_is_refused(tmp_path):
    bag = _kd_bag(tmp_path / "b", 20, compression="none")
    cid = _channel_id(bag, bf.FEATURES)

    def pl_cdr(records):
        at = _first_message(records, cid) + dataset.MESSAGE_DATA
        assert records[at:at + 2] == b"\x00\x01"
        records[at + 1] = 0x03  # PL_CDR_LE

    _rewrite_chunk_records(bag, _features_chunk(bag), pl_cdr)
    for reader in ("fast", "rosbags"):
        with pytest.raises(dataset.DatasetError, match="CDR encapsulation 00 03"):
            dataset.read_bag(bag, reader)


def _transition_with(names, values):
    def encode(stamp, _values):
        ts = bf.typestore()
        msg = ts.types["sensor_msgs/msg/JointState"](header=bf._header(ts, stamp), name=names,
                                                     position=np.asarray(values(_values), dtype=np.float64),
                                                     velocity=np.zeros(0), effort=np.zeros(0))
        return bytes(ts.serialize_cdr(msg, bf.TYPES[bf.TRANSITION]))
    return encode


@pytest.mark.parametrize("names,values,match", [
    (["reward", "terminated", "truncated", "t", "episode"], lambda v: v, "names"),          # swapped columns
    (bf.TRANSITION_FIELDS + ["extra"], lambda v: v + [7.0], "names"),                        # 6 values
    (bf.TRANSITION_FIELDS, lambda v: v + [7.0], "6 positions for 5 names"),                 # a 6th value
])
def test_transition_names_and_lengths_are_checked(tmp_path, names, values, match):
    bag = _kd_bag(tmp_path / "b", 10, transition=_transition_with(names, values))
    with pytest.raises(dataset.DatasetError, match=rf"/vkd/transition.*{match}"):
        dataset.load(bag)
    with pytest.raises(dataset.DatasetError, match="KD layout"):
        dataset.load(bag, reader="rosbags")


@pytest.mark.parametrize("budget", [-5, 0])
def test_a_budget_of_no_steps_is_refused(tmp_path, budget):
    bag = _kd_bag(tmp_path / "b", 20)
    with pytest.raises(VkdError, match="positive"):
        dataset.load(bag, budget=budget)


def test_cutting_an_episode_short_for_the_budget_warns(tmp_path):
    bag = _kd_bag(tmp_path / "b", 20)
    with pytest.warns(UserWarning, match="no whole episode fits budget=3"):
        data = dataset.load(bag, budget=3)
    assert len(data) == 3
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(dataset.load(bag, budget=10)) == 10  # whole episodes fit: no warning


# ----------------------------------------------------------------------------- 5. repair
def _chunk_index_only_bag(path: Path, n: int = 1000, compression="zstd") -> Path:
    """A complete, valid MCAP whose chunks carry only a chunk index (no message indexes)."""
    from mcap.writer import CompressionType, IndexType, Writer

    path.mkdir()
    with open(path / f"{path.name}_0.mcap", "wb") as f:
        w = Writer(f, chunk_size=512, compression=getattr(CompressionType, compression.upper()),
                   index_types=IndexType.CHUNK | IndexType.METADATA | IndexType.ATTACHMENT, use_chunking=True)
        w.start(profile="ros2", library="test")
        sid = w.register_schema(name=bf.TYPES[bf.FEATURES], encoding="ros2msg", data=b"")
        cid = w.register_channel(topic="/numbers", message_encoding="cdr", schema_id=sid)
        for k in range(n):
            w.add_message(cid, log_time=k, publish_time=k, data=struct.pack("<I", k), sequence=k)
        w.finish()
    return path


def test_repair_keeps_a_complete_bag_without_message_indexes_untouched(tmp_path):
    bag = _chunk_index_only_bag(tmp_path / "ci")
    mcap = _mcap(bag)
    before = mcap.read_bytes()
    assert b"\x07" not in {bytes([before[c.chunk_start_offset + c.chunk_length]]) for c in _chunks(bag)}
    assert len(_messages_by_chunk(bag)) == 1000
    result = repair(bag)
    assert result["was_complete"] and result["original"] is None
    assert mcap.read_bytes() == before and len(_messages_by_chunk(bag)) == 1000


def _message_chunks(bag: Path) -> dict[tuple[str, int], int]:
    """(topic, log time) -> offset of the chunk holding it, from the chunks' own records."""
    from mcap.reader import make_reader

    with open(_mcap(bag), "rb") as f:
        topics = {cid: ch.topic for cid, ch in make_reader(f).get_summary().channels.items()}
    buf = _mcap(bag).read_bytes()
    table = {}
    for c in _chunks(bag):
        rec = buf[c.chunk_start_offset: c.chunk_start_offset + c.chunk_length]
        _t0, _t1, usize, crc, comp, raw = dataset.parse_chunk(rec, "test")
        data = dataset.decompress_chunk(raw, comp, usize, crc, "test")
        for pos, op, _ in dataset.scan_records(data, "test"):
            if op == dataset.OP_MESSAGE:
                cid, _seq, log_time, _pub = dataset.MESSAGE.unpack_from(data, pos + 9)
                table[(topics[cid], log_time)] = c.chunk_start_offset
    return table


def test_repair_of_a_truncated_bag_without_message_indexes_keeps_every_complete_chunk(tmp_path):
    bag = _chunk_index_only_bag(tmp_path / "ci")
    chunks = _chunks(bag)
    table = _message_chunks(bag)
    cut = chunks[len(chunks) // 2].chunk_start_offset + 11
    mcap = _mcap(bag)
    os.truncate(mcap, cut)
    truncated = mcap.read_bytes()
    result = repair(bag)
    assert Path(result["original"]).read_bytes() == truncated
    complete = {c.chunk_start_offset for c in chunks if c.chunk_start_offset + c.chunk_length <= cut}
    want = sorted(k for k, at in table.items() if at in complete)
    assert len(want) > 100 and _messages_by_chunk(bag) == want
    assert result["messages"]["/numbers"] == len(want)


@pytest.mark.parametrize("seed", range(4))
def test_repair_of_a_bag_cut_at_a_random_point_keeps_every_complete_chunk(tmp_path, seed):
    full = _kd_bag(tmp_path / "full", 40, block=8)
    chunks = _chunks(full)
    table = _message_chunks(full)
    summary_start = chunks[-1].chunk_start_offset + chunks[-1].chunk_length
    cut = int(np.random.default_rng(seed).integers(chunks[0].chunk_start_offset + 1, summary_start))
    bag = tmp_path / "cut"
    shutil.copytree(full, bag)
    (bag / "metadata.yaml").unlink()
    os.truncate(_mcap(bag), cut)
    truncated = _mcap(bag).read_bytes()
    result = repair(bag)
    assert not result["was_complete"]
    assert Path(result["original"]).read_bytes() == truncated  # the original, byte for byte
    complete = {c.chunk_start_offset for c in chunks if c.chunk_start_offset + c.chunk_length <= cut}
    want = sorted(k for k, at in table.items() if at in complete)
    assert _messages_by_chunk(bag) == want
    assert (bag / "metadata.yaml").is_file()
    n = sum(1 for t, _ in want if t == bf.TRANSITION)
    if n:
        assert len(dataset.read_bag(bag).stamps) == n == len(dataset.read_bag(bag, "rosbags").stamps)


def test_repair_drops_only_a_corrupted_chunk_in_the_middle(tmp_path):
    bag = _kd_bag(tmp_path / "b", 40, block=8)
    chunks = _chunks(bag)
    table = _message_chunks(bag)
    bad = chunks[len(chunks) // 2]
    mcap = _mcap(bag)
    buf = bytearray(mcap.read_bytes())
    mid = bad.chunk_start_offset + bad.chunk_length - 20
    buf[mid:mid + 8] = b"\xde\xad\xbe\xef" * 2  # inside the compressed records
    mcap.write_bytes(bytes(buf))
    result = repair(bag)
    assert not result["was_complete"] and Path(result["original"]).read_bytes() == bytes(buf)
    assert [d[0] for d in result["dropped"]] == [bad.chunk_start_offset]
    assert result["chunks"] == len(chunks) - 1
    want = sorted(k for k, at in table.items() if at != bad.chunk_start_offset)
    assert len(want) < len(table) and _messages_by_chunk(bag) == want


def test_abandon_after_a_write_error_still_cuts_back_in_place(tmp_path):
    w = KDBagWriter(tmp_path / "ab", {"test": True}, block_steps=8)
    for k in range(20):
        stamp = 1_000 + k
        w.add_step(stamp, _image(stamp, "f", k), bf.encode_features(np.full(512, k, np.float32)),
                   bf.encode_action(stamp, np.array([0.1, k], np.float32), k % 2),
                   bf.encode_transition(stamp, [1.0, 0.0, 0.0, k // 5, k % 5]))
    w.stream.write(b"\x06" + b"\xff" * 40)  # the start of a block the disk had no room for
    w.stream.flush()
    w.abandon()
    assert sorted(p.name for p in (tmp_path / "ab").iterdir()) == ["ab_0.mcap", "metadata.yaml", "vkd_provenance.json"]
    data = dataset.load(tmp_path / "ab")
    assert len(data) == w.steps_flushed == 16
    assert len(dataset.read_observations(tmp_path / "ab")[0]) == 16
