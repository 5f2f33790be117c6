"""``vkd bench render``: frames/s of the fast renderer and of gymnasium's reference path,
both envs, measured side by side in one run on the same trajectory states."""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from vkd_env.render import FastRenderer, ReferenceRenderer

TARGET_RATIO = 20.0


def trajectory_states(env: str, n: int, seed: int) -> np.ndarray:
    """States from v1 trajectories under random actions (episodes reset with seed + k)."""
    import gymnasium as gym

    base = gym.make({"cartpole": "CartPole-v1", "acrobot": "Acrobot-v1"}[env]).unwrapped
    rng = np.random.default_rng(seed)
    base.reset(seed=seed)
    out, t, k = [], 0, 0
    while len(out) < n:
        out.append(np.array(base.state, dtype=np.float64))
        _, _, terminated, _, _ = base.step(int(rng.integers(base.action_space.n)))
        t += 1
        if terminated or t >= 500:
            k, t = k + 1, 0
            base.reset(seed=seed + k)
    return np.array(out)


def _rate(fn, states: np.ndarray) -> float:
    fn(states[:8])  # warm-up (compiles/loads kernels, allocates)
    start = time.perf_counter()
    fn(states)
    return len(states) / (time.perf_counter() - start)


def measure(frames: int, seed: int) -> list[dict]:
    rows = []
    for env in ("cartpole", "acrobot"):
        states = trajectory_states(env, frames, seed)
        fast, ref = FastRenderer(env), ReferenceRenderer(env)
        ref_fps = _rate(ref.frames, states)
        batch_fps = _rate(fast.frames, states)
        single_fps = _rate(lambda s: [fast.frame(x) for x in s], states)
        rows.append({"env": env, "frames": frames, "kernels": fast.kernels.name,
                     "reference_fps": ref_fps, "fast_fps": single_fps, "fast_batched_fps": batch_fps,
                     "ratio": single_fps / ref_fps, "ratio_batched": batch_fps / ref_fps,
                     "target_ratio": TARGET_RATIO})
    return rows


def run(args: argparse.Namespace) -> int:
    rows = measure(args.frames, args.seed)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'env':9s} {'reference':>11s} {'fast':>11s} {'fast batched':>13s} {'ratio':>7s} {'batched':>8s}")
    for r in rows:
        print(f"{r['env']:9s} {r['reference_fps']:9.0f}/s {r['fast_fps']:9.0f}/s {r['fast_batched_fps']:11.0f}/s "
              f"{r['ratio']:6.1f}x {r['ratio_batched']:7.1f}x")
    ok = all(r["ratio"] >= TARGET_RATIO for r in rows)
    print(f"target: fast >= {TARGET_RATIO:.0f}x the reference, frame by frame: {'met' if ok else 'NOT met'} "
          f"(kernels: {rows[0]['kernels']}; {args.frames} frames per renderer and env)")
    return 0
