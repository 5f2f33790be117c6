"""``vkd bench finetune``: env steps/s of a ``vkd finetune`` run, the cached-feature route (the frozen
encoder runs once per rollout sample) against a features-extractor route that encodes each
minibatch's frames again in every PPO epoch, side by side in one run with the same seed and config.

Both routes compute the same features (re-encoding the same frames); they differ only by the float
rounding of differently batched convolutions (not checked here) and in time. The evaluation episodes of the curve are left out (one point
at the start and at the end), so the rate is rollout + update. The students are the shipped heads of ``--env``
(``models/heads/<env>_seed0_<head>.pt``): an env without them is refused before any run, saying how to distil one."""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from vkd_policy import paths
from vkd_train.learn import finetune as ft


def measure(env: str, head: str, steps: int, seed: int, unfreeze_last: bool = False) -> dict:
    student = paths.shipped_head(env, head)
    out: dict = {"env": env, "head": head, "steps": steps, "unfreeze_last": unfreeze_last}
    for route, recompute in (("cached", False), ("recompute", True)):
        with tempfile.TemporaryDirectory() as tmp:
            cfg = {**ft.DEFAULTS, "env": env, "seed": seed, "steps": steps, "student": str(student),
                   "random_head": None, "teacher": None, "out": str(Path(tmp) / "ft"), "eval_episodes": 1,
                   "final_episodes": 1, "chunk": max(1, steps // (ft.DEFAULTS["n_envs"] * ft.DEFAULTS["n_steps"])),
                   "unfreeze_last": unfreeze_last}
            start = time.perf_counter()
            r = ft.finetune(cfg, progress=False, recompute_features=recompute)
            out[route] = {"env_steps": r["env_steps"], "train_seconds": r["train_seconds"],
                          "env_steps_per_s": r["env_steps_per_s"], "wall_s": time.perf_counter() - start}
    out["ratio"] = out["cached"]["env_steps_per_s"] / out["recompute"]["env_steps_per_s"]
    return out


def run(args: argparse.Namespace) -> int:
    from vkd_env.envs import spec

    spec(args.env)  # an unknown id, no rgb_array render, continuous actions: refused first
    for head in args.heads:  # every student there before the first run starts
        paths.shipped_head(args.env, head)
    rows = [measure(args.env, head, args.steps, args.seed, args.unfreeze_last) for head in args.heads]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"vkd finetune on {args.env}, {rows[0]['cached']['env_steps']} env steps per route "
          f"({ft.DEFAULTS['n_envs']} envs x {ft.DEFAULTS['n_steps']} steps per update, {ft.DEFAULTS['epochs']} epochs"
          f"{', --unfreeze-last' if args.unfreeze_last else ''}); env steps/s of rollout + PPO update:")
    print(f"  {'head':10s} {'cached features':>16s} {'re-encoded/epoch':>17s} {'ratio':>6s}")
    for r in rows:
        print(f"  {r['head']:10s} {r['cached']['env_steps_per_s']:16,.0f} {r['recompute']['env_steps_per_s']:17,.0f} "
              f"{r['ratio']:5.2f}x")
    return 0
