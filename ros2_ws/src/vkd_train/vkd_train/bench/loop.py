"""``vkd bench loop``: the lockstep loop over ROS 2 against the same loop in one process.

For each head: ``env_node`` + ``head_node`` (real processes, lockstep) run ``--steps`` steps;
reported are lockstep steps/s and the frame->action latency p50/p99 as env_node measures it (from
publishing an observation to receiving the action that answers it), side by side with the
in-process loop (``PixelEnv.step`` + ``Policy.act`` at batch 1: steps/s and policy latency).
Targets on 2 cores: >= 400 lockstep steps/s with the angle head; p99 frame->action <= 5 ms.
Heads without a shipped checkpoint are benchmarked with freshly initialised weights (speed does not
depend on the weights); the teacher is the shipped one for ``--env``.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

HEADS = ("teacher", "d512", "d16", "d8", "angle", "amplitude")
TARGET_STEPS, TARGET_P99 = 400.0, 5.0


def in_process(policy, env: str, steps: int, seed: int) -> dict:
    import torch

    from vkd_env.envs import PixelEnv

    torch.set_num_threads(1)
    e = PixelEnv(env)
    obs, _ = e.reset(seed=seed)
    lat = []
    start = time.perf_counter()
    for _ in range(steps):
        t0 = time.perf_counter()
        a = int(policy.act(obs)[0])
        lat.append(1000 * (time.perf_counter() - t0))
        obs, _, term, trunc, _ = e.step(a)
        if term or trunc:
            obs, _ = e.reset()
    wall = time.perf_counter() - start
    return {"steps_per_s": steps / wall, "policy_p50_ms": float(np.percentile(lat, 50)),
            "policy_p99_ms": float(np.percentile(lat, 99))}


def over_ros(env: str, head: str, teacher: Path, ckpt: Path | None, steps: int, seed: int) -> dict:
    from vkd_train.launch.ros_eval import RosLoop

    loop = RosLoop(env, head, teacher, ckpt, seed=seed, episodes=0)
    try:
        d = lambda: loop.diagnostics.get("vkd/env_node", {})  # noqa: E731
        loop.spin_until(lambda: int(d().get("steps", 0)) >= 20, 120, "the loop to start")
        s0, t0 = int(d()["steps"]), time.monotonic()
        loop.spin_until(lambda: int(d().get("steps", 0)) >= s0 + steps, 600, f"{steps} steps")
        s1, t1 = int(d()["steps"]), time.monotonic()
        diag = d()
    finally:
        loop.close()
    return {"steps_per_s": (s1 - s0) / (t1 - t0), "frame_to_action_p50_ms": float(diag["wait_p50_ms"]),
            "frame_to_action_p99_ms": float(diag["wait_p99_ms"])}


def measure(env: str, steps: int, seed: int, heads=HEADS) -> list[dict]:
    from vkd_policy import load_policy, make_head
    from vkd_policy.paths import default_head_path, default_teacher_path
    from vkd_policy.policy import save_head

    teacher = default_teacher_path(env)
    tmp = Path(tempfile.mkdtemp(prefix="vkd-bench-loop-"))
    tpol = load_policy(teacher)
    rows = []
    for head in heads:
        ckpt = None
        if head != "teacher":
            ckpt = default_head_path(env, head)
            if not ckpt.is_file():
                ckpt = tmp / f"{head}.pt"
                save_head(ckpt, head, make_head(head, tpol.n_actions), tpol.n_actions, tpol.metadata["env_id"],
                          tpol.metadata["encoder_sha256"], str(teacher), {"bench": True})
        policy = tpol if head == "teacher" else load_policy(ckpt, teacher=teacher)
        rows.append({"head": head, "in_process": in_process(policy, env, min(steps, 2000), seed),
                     "ros": over_ros(env, head, teacher, ckpt, steps, seed)})
    return rows


def run(args: argparse.Namespace) -> int:
    rows = measure(args.env, args.steps, args.seed, tuple(args.heads))
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'head':10s} {'ROS steps/s':>12s} {'p50 ms':>8s} {'p99 ms':>8s} | {'in-process steps/s':>19s} {'policy p99 ms':>14s}")
    for r in rows:
        ros, loc = r["ros"], r["in_process"]
        print(f"{r['head']:10s} {ros['steps_per_s']:12.0f} {ros['frame_to_action_p50_ms']:8.2f} {ros['frame_to_action_p99_ms']:8.2f} | "
              f"{loc['steps_per_s']:19.0f} {loc['policy_p99_ms']:14.2f}")
    angle = next((r for r in rows if r["head"] == "angle"), None)
    if angle:
        ok = angle["ros"]["steps_per_s"] >= TARGET_STEPS and angle["ros"]["frame_to_action_p99_ms"] <= TARGET_P99
        print(f"angle over ROS: {angle['ros']['steps_per_s']:.0f} steps/s (target >= {TARGET_STEPS:.0f}), p99 "
              f"{angle['ros']['frame_to_action_p99_ms']:.2f} ms (target <= {TARGET_P99:.0f}): {'met' if ok else 'NOT met'}")
    return 0
