"""``vkd bag info`` and ``vkd bag repair``."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from vkd_env.errors import VkdError


def describe(path: str | Path) -> dict:
    """Episodes, steps, returns, teacher, provenance and topics of a KD bag."""
    from vkd_train.bags.dataset import _episodes, read_bag

    from vkd_train.bags.metadata import read_metadata

    path = Path(path)
    meta = read_metadata(path)
    bag = read_bag(path)
    eps = _episodes(bag)
    returns = [float(bag.transitions[rows, 0].sum()) for rows in eps]
    prov = meta.get("custom_data") or {}
    return {"path": str(path), "steps": int(len(bag.stamps)), "episodes": len(eps),
            "returns": returns, "return_mean": float(np.mean(returns)) if returns else None,
            "return_std": float(np.std(returns)) if returns else None,
            "teacher": prov.get("teacher"), "teacher_sha256": prov.get("teacher_sha256"), "env_id": prov.get("env_id"),
            "provenance": prov, "duration_s": float(meta["duration"].get("nanoseconds") or 0) / 1e9,
            "version": meta["version"], "storage": meta["storage_identifier"],
            "topics": {str(t["topic_metadata"].get("name")): {"type": t["topic_metadata"].get("type"),
                                                              "count": t.get("message_count")}
                       for t in meta["topics_with_message_count"]}}


def info(args: argparse.Namespace) -> int:
    d = describe(args.path)
    if args.json:
        print(json.dumps(d, indent=2))
        return 0
    print(f"bag        {d['path']} (rosbag2 v{d['version']}, {d['storage']})")
    print(f"env        {d['env_id']}")
    print(f"teacher    {d['teacher']} (sha256 {str(d['teacher_sha256'])[:16]}...)")
    print(f"episodes   {d['episodes']}, steps {d['steps']}, return {d['return_mean']:.1f} ± {d['return_std']:.1f}")
    print("topics:")
    for name, t in d["topics"].items():
        print(f"  {name:20s} {t['type']:40s} {t['count']}")
    print("provenance:")
    for k, v in d["provenance"].items():
        print(f"  {k:14s} {v}")
    return 0


def repair(args: argparse.Namespace) -> int:
    from vkd_train.bags.repair import repair as do_repair

    result = do_repair(args.path)
    if result["was_complete"]:
        done = "metadata.yaml rewritten" if result["metadata_rewritten"] else "nothing to repair"
        print(f"{args.path} was complete; {done}")
    else:
        msgs = ", ".join(f"{k} {v}" for k, v in sorted(result["messages"].items()))
        dropped = "; ".join(f"{n} bytes at offset {at} ({why})" for at, n, why in result["dropped"]) or "nothing"
        print(f"repaired {args.path}: kept {result['chunks']} chunks ({msgs}); dropped {dropped}")
        if result["original"]:
            print(f"the original file is kept unchanged as {result['original']}")
    return 0


def play(args: argparse.Namespace) -> int:
    """``vkd bag play``: the player node in this shell's ROS domain.

    Ctrl-C or SIGTERM (any number of them) stop it cleanly: the signal is passed on to the player,
    which prints what it played and got answered so far; this command then exits with its code.
    """
    import math
    import os
    import signal
    import subprocess

    from vkd_train.launch.processes import check_namespace, namespace_args, ros2_command

    if not (Path(args.path) / "metadata.yaml").is_file():
        raise VkdError(f"{args.path} is not a bag directory", "pass a bag written by vkd record")
    if not (math.isfinite(args.rate) and 0.1 <= args.rate <= 100_000):
        raise VkdError(f"--rate {args.rate:g} is not a rate in [0.1, 100000] Hz", "pass e.g. --rate 50")
    ns = namespace_args(check_namespace(getattr(args, "namespace", "/")))
    cmd = [ros2_command(), "run", "vkd_train", "player", "--ros-args", *ns, "-p", f"bag:={args.path}",
           "-p", f"mode:={args.mode}", "-p", f"rate_hz:={float(args.rate)}"]
    child = subprocess.Popen(cmd, env=dict(os.environ))

    def forward(signum, _frame) -> None:
        if child.poll() is None:
            child.send_signal(signum)

    previous = {sig: signal.signal(sig, forward) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        code = child.wait()
    finally:
        for sig in previous:  # the player is gone: a late signal must not interrupt this process's exit
            signal.signal(sig, signal.SIG_IGN)
    return code if code >= 0 else 128 - code
