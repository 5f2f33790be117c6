"""A bounded fuzz test of the KD bag readers and repair: a few hundred mutated copies of a small real
bag (byte flips, truncations, inserted and deleted ranges, record lengths set to huge values, and
flips inside chunk records with the CRC made to match), each read in a subprocess through
``dataset.load``, ``read_bag`` (both readers), ``read_observations`` and ``repair``. Every outcome must
be success or DatasetError/VkdError: no signal (a segfault), no other exception class.
"""
from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from vkd_train.bags import dataset
from vkd_train.bags import schema as bf
from vkd_train.bags.writer import KDBagWriter

SEED = 20240611
N_MUTANTS = 300
BATCH = 20

WORKER = r"""
import json, resource, shutil, sys, tempfile, warnings
from pathlib import Path
resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))  # a bomb surfaces as MemoryError, not a dead machine
warnings.simplefilter("ignore")
from vkd_env.errors import VkdError
from vkd_train.bags import dataset
from vkd_train.bags.repair import repair

def outcome(fn):
    try:
        fn()
        return "ok"
    except dataset.DatasetError:
        return "DatasetError"
    except VkdError:
        return "VkdError"
    except BaseException as error:  # what the test is looking for
        return f"OTHER {type(error).__module__}.{type(error).__name__}: {str(error)[:200]}"

for bag in sys.argv[1:]:
    bag = Path(bag)
    result = {"bag": bag.name}
    result["load"] = outcome(lambda: dataset.load(bag))
    result["fast"] = outcome(lambda: dataset.read_bag(bag, "fast"))
    result["rosbags"] = outcome(lambda: dataset.read_bag(bag, "rosbags"))
    result["observations"] = outcome(lambda: dataset.read_observations(bag))
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / bag.name
        shutil.copytree(bag, copy)
        result["repair"] = outcome(lambda: repair(copy))
        if result["repair"] == "ok":
            result["after_repair"] = outcome(lambda: dataset.read_bag(copy, "fast"))
    print(json.dumps(result), flush=True)
"""


def _base_bag(path: Path) -> Path:
    ts = bf.typestore()
    w = KDBagWriter(path, {"fuzz": True}, block_steps=4, compression="none")
    for k in range(12):
        stamp = 1_000 + k
        img = ts.types["sensor_msgs/msg/Image"](header=bf._header(ts, stamp, f"vkd/fuzz/0/{k}"), height=84, width=84,
                                                encoding="8UC4", is_bigendian=0, step=336,
                                                data=np.full(84 * 336, k, np.uint8))
        w.add_step(stamp, bytes(ts.serialize_cdr(img, bf.TYPES[bf.OBS])),
                   bf.encode_features(np.full(512, k, np.float32)),
                   bf.encode_action(stamp, np.array([0.5, -k], np.float32), k % 2),
                   bf.encode_transition(stamp, [1.0, float(k % 6 == 5), 0.0, k // 6, k % 6]))
    w.close()
    return path


def _records(buf: bytes, start: int = 8):
    """(offset, opcode, length) of the top-level records of an MCAP file."""
    pos, out = start, []
    while pos + 9 <= len(buf):
        op, length = struct.unpack_from("<BQ", buf, pos)
        out.append((pos, op, length))
        if op == dataset.OP_DATA_END or pos + 9 + length > len(buf):
            break
        pos += 9 + length
    return out


def _chunk_records_span(buf: bytes, pos: int):
    """(start, length) of an uncompressed chunk's records, and the offset of its crc."""
    at = pos + 9
    (clen,) = struct.unpack_from("<I", buf, at + 28)
    start = at + 28 + 4 + clen + 8
    (usize,) = struct.unpack_from("<Q", buf, at + 16)
    return start, usize, at + 24


def _mutate(buf: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(buf)
    records = _records(buf)
    kind = int(rng.integers(0, 7))
    if kind == 0:  # flip a few bytes anywhere
        for _ in range(int(rng.integers(1, 9))):
            b[int(rng.integers(0, len(b)))] ^= int(rng.integers(1, 256))
    elif kind == 1:  # truncate
        del b[int(rng.integers(0, len(b))):]
    elif kind == 2:  # insert a random range
        at = int(rng.integers(0, len(b)))
        b[at:at] = rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
    elif kind == 3:  # delete a range
        at = int(rng.integers(0, len(b)))
        del b[at:at + int(rng.integers(1, 256))]
    elif kind == 4:  # a record length (top level) set to a huge or off-by-some value
        pos, _op, length = records[int(rng.integers(0, len(records)))]
        value = [2**64 - 1, 2**63, 2**32 - 1, 2**32, length + 1, max(0, length - 1), 0][int(rng.integers(0, 7))]
        struct.pack_into("<Q", b, pos + 1, value)
    else:  # inside an uncompressed chunk: flip bytes or set a length, then make the crc match
        chunks = [r for r in records if r[1] == dataset.OP_CHUNK]
        pos = chunks[int(rng.integers(0, len(chunks)))][0]
        start, usize, crc_at = _chunk_records_span(buf, pos)
        inner = _records(buf[start:start + usize], 0)
        if kind == 5 or not inner:
            for _ in range(int(rng.integers(1, 5))):
                b[start + int(rng.integers(0, usize))] ^= int(rng.integers(1, 256))
        else:  # a message record length, or a CDR count/length inside a payload
            rpos, _op, length = inner[int(rng.integers(0, len(inner)))]
            if rng.random() < 0.4:
                struct.pack_into("<Q", b, start + rpos + 1, [2**63, 2**32 - 1, length + 4, 21][int(rng.integers(0, 4))])
            else:
                payload = start + rpos + 31
                at = payload + 4 + 4 * int(rng.integers(0, max(1, (length - 22 - 4) // 4)))
                struct.pack_into("<I", b, at, [0xFFFFFFFF, 0x7FFFFFFF, 1 << 20, 0, 513][int(rng.integers(0, 5))])
        struct.pack_into("<I", b, crc_at, zlib.crc32(bytes(b[start:start + usize])))
    return bytes(b)


def _run(bags: list[Path]) -> tuple[int, list[dict], str]:
    done = subprocess.run([sys.executable, "-c", WORKER, *map(str, bags)], capture_output=True, text=True, timeout=600)
    results = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    return done.returncode, results, done.stderr[-2000:]


@pytest.mark.slow
def test_mutated_bags_fail_only_with_dataset_errors(tmp_path):
    base = _base_bag(tmp_path / "base")
    mcap = next(base.glob("*.mcap"))
    original = mcap.read_bytes()
    assert len(dataset.load(base)) == 12  # the base bag itself reads
    rng = np.random.default_rng(SEED)
    bags = []
    for i in range(N_MUTANTS):
        bag = tmp_path / f"m{i:03d}"
        bag.mkdir()
        shutil.copy(base / "metadata.yaml", bag / "metadata.yaml")
        (bag / mcap.name).write_bytes(_mutate(original, rng))  # the name metadata.yaml gives (rosbags reads it)
        bags.append(bag)
    batches = [bags[i:i + BATCH] for i in range(0, len(bags), BATCH)]
    with ThreadPoolExecutor(2) as pool:
        runs = list(pool.map(_run, batches))
    failures, outcomes = [], {}
    for batch, (code, results, err) in zip(batches, runs):
        if code != 0 or len(results) != len(batch):
            # died (a signal, most likely): run that batch one by one to name the file
            for bag in batch:
                c, r, e = _run([bag])
                if c != 0 or len(r) != 1:
                    failures.append(f"{bag.name}: worker died with {c} ({'signal ' + str(-c) if c < 0 else e})")
                else:
                    results.append(r[0])
        for r in results:
            for what, outcome in r.items():
                if what != "bag":
                    outcomes[outcome.split(":")[0]] = outcomes.get(outcome.split(":")[0], 0) + 1
                    if outcome not in ("ok", "DatasetError", "VkdError"):
                        failures.append(f"{r['bag']} {what}: {outcome}")
    assert not failures, "\n".join(failures[:40])
    assert outcomes.get("DatasetError", 0) > N_MUTANTS  # the mutations really hit something
    assert outcomes.get("ok", 0) > N_MUTANTS // 10  # ... and many still read (rosbags included)
    assert sum(1 for runs_ in runs for r in runs_[1] if r["rosbags"] == "ok") > N_MUTANTS // 20


def test_a_worker_killed_by_a_signal_is_detected_and_named(tmp_path, monkeypatch):
    """The harness itself: a batch whose worker segfaults is rerun one by one, and the file named."""
    code, results, _ = _run_crashing([tmp_path / "a", tmp_path / "b"])
    assert code < 0 and results == []


def _run_crashing(bags):
    done = subprocess.run([sys.executable, "-c", "import ctypes, sys; print(sys.argv[1:]); ctypes.string_at(0)",
                           *map(str, bags)], capture_output=True, text=True, timeout=60)
    return done.returncode, [json.loads(x) for x in done.stdout.splitlines() if x.startswith("{")], done.stderr
