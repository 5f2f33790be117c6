"""``vkd bench readout``: what finite shots cost a whole evaluation. The shipped Angle and Amplitude heads
of ``--env`` (``models/heads/<env>_seed0_<head>.pt``) are evaluated over ``--episodes`` seeded episodes
twice, side by side in one run: with the exact <Z> and with each <Z> estimated from ``--shots`` joint
shots per frame (:mod:`vkd_policy.noise`, as ``vkd evaluate --shots`` and head_node's ``shots`` do).
The ratio of the two wall times is the number (issue target: <= 2x at 1024 shots over 100 episodes); both
evaluations' returns are printed too (shots change the actions where a head's logits are close, so the
episodes may differ: their steps are counted, and the ratio is of wall time per env step as well).

Everything but the head's read-out is the same: the frames, their rendering and the encoder dominate
an evaluation, which is why shots cost little on top of it.
"""
from __future__ import annotations

import argparse
import json

from vkd_policy import load_policy, paths
from vkd_policy.readout import configure_readout
from vkd_train.learn.evaluation import evaluate, policy_act

TARGET = 2.0  # the issue's: an evaluation at 1024 shots costs at most twice the exact one


def measure(env: str, head: str, episodes: int, shots: int, seed: int, repeats: int = 1) -> dict:
    """Exact and ``shots`` evaluations of one shipped head, alternated ``repeats`` times, best wall kept."""
    checkpoint = paths.shipped_head(env, head)
    policy = load_policy(checkpoint)
    best: dict = {}
    for _ in range(repeats):
        for side, n in (("exact", 0), ("sampled", shots)):
            configure_readout(policy.head, n, "", "", seed)  # the same generator seed for every repeat
            r = evaluate(policy_act(policy), env, episodes, seed)
            if side not in best or r["wall_s"] < best[side]["wall_s"]:
                best[side] = {k: r[k] for k in ("mean", "std", "steps", "wall_s", "steps_per_s")}
    configure_readout(policy.head, 0, "", "", seed)
    return {"env": env, "head": head, "checkpoint": str(checkpoint), "episodes": episodes, "shots": shots, **best,
            "ratio_wall": best["sampled"]["wall_s"] / best["exact"]["wall_s"],
            "ratio_per_step": best["exact"]["steps_per_s"] / best["sampled"]["steps_per_s"]}


def run(args: argparse.Namespace) -> int:
    from vkd_env.envs import spec

    import torch

    spec(args.env)  # an unknown id, no rgb_array render, continuous actions: refused first
    torch.set_num_threads(1)
    for head in args.heads:  # every head there before the first evaluation starts
        paths.shipped_head(args.env, head)
    rows = [measure(args.env, head, args.episodes, args.shots, args.seed, args.repeats) for head in args.heads]
    met = all(r["ratio_per_step"] <= TARGET for r in rows)
    if args.json:
        print(json.dumps({"rows": rows, "target": TARGET, "met": met}, indent=2))
        return 0
    print(f"{args.env}: {args.episodes} episodes (seeds {args.seed}..), exact <Z> vs {args.shots} shots per <Z>, "
          f"shipped heads, one thread; best of {args.repeats}")
    print(f"  {'head':10s} {'exact':>22s} {f'{args.shots} shots':>22s} {'wall ratio':>10s} {'per step':>9s}  "
          f"target <= {TARGET:.0f}x")
    for r in rows:
        e, s = r["exact"], r["sampled"]
        print(f"  {r['head']:10s} {e['wall_s']:6.1f}s {e['mean']:7.1f} ({e['steps']:6d} st) "
              f"{s['wall_s']:6.1f}s {s['mean']:7.1f} ({s['steps']:6d} st) {r['ratio_wall']:9.2f}x {r['ratio_per_step']:8.2f}x  "
              f"{'met' if r['ratio_per_step'] <= TARGET else 'NOT met'}")
    print(f"all targets: {'met' if met else 'NOT met'}")
    return 0
