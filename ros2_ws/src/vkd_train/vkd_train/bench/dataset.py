"""``vkd bench dataset``: reading a KD bag's feature-level topics, the fast CDR path against rosbags'
``AnyReader`` + deserialise, side by side in one run on the same bag (target: >= 50k steps/s)."""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from vkd_train.bags import schema as bf
from vkd_train.bags import dataset
from vkd_train.bags.writer import KDBagWriter

TARGET = 50_000


def synthetic_bag(path: Path, steps: int, seed: int) -> Path:
    """A bag shaped like a recorded one (images included), so the reader does the real work."""
    rng = np.random.default_rng(seed)
    from vkd_env.topics import observation_to_image
    from rclpy.serialization import serialize_message

    obs = np.full((4, 84, 84), 255, np.uint8)
    w = KDBagWriter(path, {"synthetic": True, "seed": seed})
    for k in range(steps):
        stamp = 1_000_000_000 + 20_000_000 * k
        obs[:, 40:44, (k % 70):(k % 70) + 8] = 0
        img = serialize_message(observation_to_image(obs, stamp, "bench"))
        logits = rng.normal(size=2).astype(np.float32)
        w.add_step(stamp, img, bf.encode_features(rng.random(512, dtype=np.float32)),
                   bf.encode_action(stamp, logits, int(logits.argmax())),
                   bf.encode_transition(stamp, [1.0, 0.0, 0.0, k // 500, k % 500]))
    w.close()
    return path


def measure(steps: int, seed: int, bag: str | None = None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(bag) if bag else synthetic_bag(Path(tmp) / "bench", steps, seed)
        out = {"bag": str(path) if bag else f"synthetic, {steps} steps"}
        for reader in ("fast", "rosbags"):
            start = time.perf_counter()
            arrays = dataset.read_bag(path, reader)
            elapsed = time.perf_counter() - start
            out[reader] = {"seconds": elapsed, "steps": len(arrays.stamps), "steps_per_s": len(arrays.stamps) / elapsed}
            out[f"{reader}_sha256"] = arrays.sha256
    out["ratio"] = out["fast"]["steps_per_s"] / out["rosbags"]["steps_per_s"]
    out["identical"] = out["fast_sha256"] == out["rosbags_sha256"]
    out["target_steps_per_s"] = TARGET
    return out


def run(args: argparse.Namespace) -> int:
    r = measure(args.steps, args.seed, args.bag)
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    print(f"bag: {r['bag']}")
    for reader in ("fast", "rosbags"):
        print(f"  {reader:8s} {r[reader]['steps_per_s']:10,.0f} steps/s ({r[reader]['seconds']:.2f} s)")
    print(f"  fast is {r['ratio']:.1f}x rosbags; identical arrays: {r['identical']}; "
          f"target >= {TARGET:,} steps/s: {'met' if r['fast']['steps_per_s'] >= TARGET else 'NOT met'}")
    return 0
