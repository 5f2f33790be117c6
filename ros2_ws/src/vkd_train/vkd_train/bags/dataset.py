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
has at most N steps (if not even one episode fits, the first one is cut to N steps).
``budget=None`` takes everything.

**Readers.** ``reader="fast"`` (default) reads the CDR payloads straight out of the MCAP chunks:
only chunks that hold the feature-level topics are decompressed (the recorder writes images into
chunks of their own), message positions come from the MCAP message indexes, and fixed-layout
payloads are sliced with numpy, no per-message Python object. ``reader="rosbags"`` deserialises
every message with rosbags' ``AnyReader``; tests check both give identical arrays.
"""
from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vkd_env.errors import VkdError
from vkd_train.bags import schema as bf

FEATURE_DIM = 512
MESSAGE_DATA = 31  # opcode(1) length(8) channel(2) sequence(4) log_time(8) publish_time(8)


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
    return files[0]


# ----------------------------------------------------------------------------- fast reader
def _read_fast(path: Path, wanted=(bf.FEATURES, bf.ACTION, bf.TRANSITION)) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """For each wanted topic: (log times, payload matrix [n, size] uint8), sorted by time."""
    from mcap.reader import make_reader

    out: dict[str, list] = {t: [] for t in wanted}
    with open(_mcap_file(path), "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception as error:  # noqa: BLE001 - a truncated file surfaces in many ways
            summary = None
            reason = error
        if summary is None or not summary.chunk_indexes:
            raise DatasetError(f"{path} has no readable summary ({locals().get('reason', 'no chunk index')})",
                               f"a killed recording? run `vkd bag repair {path}` first")
        channels = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in wanted}
        import zstandard

        dctx = zstandard.ZstdDecompressor()
        for ci in summary.chunk_indexes:
            mine = {cid: off for cid, off in ci.message_index_offsets.items() if cid in channels}
            if not mine:
                continue  # an image chunk: never decompressed
            f.seek(ci.chunk_start_offset)
            record = f.read(ci.chunk_length)
            body = memoryview(record)[9:]
            _t0, _t1, usize, _crc = struct.unpack_from("<QQQI", body, 0)
            (clen,) = struct.unpack_from("<I", body, 28)
            compression = bytes(body[32:32 + clen]).decode()
            at = 32 + clen
            (rlen,) = struct.unpack_from("<Q", body, at)
            raw = body[at + 8: at + 8 + rlen]
            if compression == "zstd":
                data = dctx.decompress(raw, max_output_size=usize)
            elif compression == "":
                data = bytes(raw)
            else:
                import lz4.frame

                data = lz4.frame.decompress(bytes(raw))
            buf = np.frombuffer(data, dtype=np.uint8)
            for cid, off in mine.items():
                f.seek(off)
                head = f.read(15)
                (length,) = struct.unpack_from("<Q", head, 1)
                f.seek(off)
                idx = f.read(9 + length)
                (n_bytes,) = struct.unpack_from("<I", idx, 11)
                pairs = np.frombuffer(idx, dtype="<u8", count=n_bytes // 8, offset=15).reshape(-1, 2)
                offsets = pairs[:, 1].astype(np.int64)
                first = struct.unpack_from("<Q", data, int(offsets[0]) + 1)[0]
                size = int(first) - 22  # payload bytes (record length less channel, sequence, two times)
                # fixed-layout payloads: every record must be as long as the first, then slice them all
                rec_len = buf[(offsets[:, None] + 1 + np.arange(8)).ravel()].reshape(-1, 8).view("<u8").ravel()
                if not np.all(rec_len == first):
                    raise DatasetError(f"{path}: {channels[cid]} messages of differing sizes",
                                       "this bag was not written by vkd record")
                log = buf[(offsets[:, None] + 15 + np.arange(8)).ravel()].reshape(-1, 8).view("<u8").ravel()
                out[channels[cid]].append((log.astype(np.int64), _rows(buf, offsets + MESSAGE_DATA, size)))
    merged = {}
    for topic in wanted:
        if not out[topic]:
            raise DatasetError(f"{path} has no {topic} messages", "record it with `vkd record` (a KD bag)")
        stamps = np.concatenate([s for s, _ in out[topic]])
        payload = np.concatenate([p for _, p in out[topic]])
        order = np.argsort(stamps, kind="stable")
        merged[topic] = (stamps[order], payload[order])
    return merged


def _rows(buf: np.ndarray, starts: np.ndarray, size: int) -> np.ndarray:
    """Copy ``size`` bytes at each start into an [n, size] matrix: a strided view when the records
    are evenly spaced (the recorder's blocks), else a gather."""
    steps = np.diff(starts)
    if len(starts) > 1 and np.all(steps == steps[0]) and steps[0] >= size:
        view = np.lib.stride_tricks.as_strided(buf[starts[0]:], shape=(len(starts), size), strides=(int(steps[0]), 1))
        return view.copy()
    return buf[(starts[:, None] + np.arange(size)).ravel()].reshape(-1, size)


def _decode_fast(path: Path, parts: dict) -> BagArrays:
    fs, fp = parts[bf.FEATURES]
    features = np.ascontiguousarray(fp[:, -4 * FEATURE_DIM:]).view("<f4")
    dims = np.ascontiguousarray(fp[:, -4 * FEATURE_DIM - 4: -4 * FEATURE_DIM]).view("<u4").ravel()
    if not np.all(dims == FEATURE_DIM):
        raise DatasetError(f"{path}: {bf.FEATURES} does not hold {FEATURE_DIM} floats per step", "record with vkd record")
    as_, ap = parts[bf.ACTION]
    n_buttons = np.ascontiguousarray(ap[:, -8:-4]).view("<u4").ravel()
    if not np.all(n_buttons == 1):
        raise DatasetError(f"{path}: {bf.ACTION} messages without exactly one button (the action)", "record with vkd record")
    actions = np.ascontiguousarray(ap[:, -4:]).view("<i4").ravel().astype(np.int64)
    # axes: count then floats, just before the buttons sequence
    n_axes = None
    for a in range(1, 16):
        if np.all(np.ascontiguousarray(ap[:, -8 - 4 * a - 4: -8 - 4 * a]).view("<u4").ravel() == a):
            n_axes = a
            break
    if n_axes is None:
        raise DatasetError(f"{path}: cannot find the logits in {bf.ACTION}", "record with vkd record")
    logits = np.ascontiguousarray(ap[:, -8 - 4 * n_axes: -8]).view("<f4")
    a_sec = np.ascontiguousarray(ap[:, 4:8]).view("<i4").ravel().astype(np.int64)
    a_nsec = np.ascontiguousarray(ap[:, 8:12]).view("<u4").ravel().astype(np.int64)
    ts_, tp = parts[bf.TRANSITION]
    transitions = np.ascontiguousarray(tp[:, -8 - 40: -8]).view("<f8")
    t_sec = np.ascontiguousarray(tp[:, 4:8]).view("<i4").ravel().astype(np.int64)
    t_nsec = np.ascontiguousarray(tp[:, 8:12]).view("<u4").ravel().astype(np.int64)
    _check_alignment(path, fs, as_, ts_, a_sec * 1_000_000_000 + a_nsec, t_sec * 1_000_000_000 + t_nsec)
    return BagArrays(str(path), fs, features, logits, actions, transitions)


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
def _read_rosbags(path: Path) -> BagArrays:
    from rosbags.highlevel import AnyReader

    topics = (bf.FEATURES, bf.ACTION, bf.TRANSITION)
    rows: dict[str, list] = {t: [] for t in topics}
    with AnyReader([path], default_typestore=bf.typestore()) as reader:
        conns = [c for c in reader.connections if c.topic in topics]
        for conn, stamp, raw in reader.messages(connections=conns):
            rows[conn.topic].append((stamp, reader.deserialize(raw, conn.msgtype)))
    for t in topics:
        rows[t].sort(key=lambda r: r[0])
        if not rows[t]:
            raise DatasetError(f"{path} has no {t} messages", "record it with `vkd record` (a KD bag)")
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


def read_bag(path: str | Path, reader: str = "fast") -> BagArrays:
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path} does not exist", "pass the bag directory given to `vkd record --out`")
    arrays = _read_fast(path) if reader == "fast" else None
    bag = _decode_fast(path, arrays) if reader == "fast" else _read_rosbags(path)
    h = hashlib.sha256()
    for a in (bag.stamps, bag.features, bag.logits, bag.actions, bag.transitions):
        h.update(np.ascontiguousarray(a).tobytes())
    bag.sha256 = h.hexdigest()
    return bag


def read_observations(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The recorded observations of a KD bag: (stamps [N], uint8 [N, 4, 84, 84]), by stamp."""
    path = Path(path)
    stamps, payload = _read_fast(path, (bf.OBS,))[bf.OBS]
    size = 84 * 84 * 4
    frames = np.ascontiguousarray(payload[:, -size:]).reshape(-1, 84, 84, 4).transpose(0, 3, 1, 2)
    return stamps, np.ascontiguousarray(frames)


def _episodes(bag: BagArrays) -> list[np.ndarray]:
    """Row indices of each episode, checked to run t = 0, 1, 2, ... without gaps."""
    ep = bag.transitions[:, 3].astype(np.int64)
    t = bag.transitions[:, 4].astype(np.int64)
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
    if isinstance(paths, (str, Path)):
        paths = [paths]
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
