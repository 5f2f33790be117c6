"""``vkd demo`` (what ``make demo`` runs): the staged pipeline at small scale, over real ROS 2.

1. record episodes of a shipped teacher into a KD bag (``recorder`` + ``env_node``, lockstep);
2. distil an Angle VQC head and a Classical D8 control from the bag;
3. deploy the teacher and each student with ``env_node`` + ``head_node`` and play episodes;
4. print a table (returns over ROS, head parameters, training time) and write a plot.

Everything goes to ``runs/demo/<timestamp>/`` (``--out`` to choose); nothing in the repository changes.
``--env`` takes any task vkd takes; its teacher is ``--teacher`` or the shipped ``models/teachers/<env>_seed0.pt``
(missing: refused before any work, with the ``vkd teacher`` command that trains it).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from vkd_env.envs import n_actions as actions_of, spec
from vkd_env.errors import VkdError


def _step(n: int, total: int, text: str) -> None:
    print(f"\n[{n}/{total}] {text}", flush=True)


def plot(rows: list[dict], path: Path, env: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    names = [r["name"] for r in rows]
    means = [r["mean"] for r in rows]
    ax.bar(names, means, color=["#777777", "#3b7dd8", "#d8743b"][: len(rows)])
    for i, r in enumerate(rows):
        ax.scatter([i] * len(r["returns"]), r["returns"], color="black", s=12, zorder=3)
    threshold = spec(env).reward_threshold
    if threshold is not None:
        ax.axhline(threshold, ls="--", color="grey", lw=1, label=f"solved ({threshold:g})")
    ax.set_ylabel("episode return over ROS 2")
    ax.set_title(f"vkd demo: teacher vs distilled students ({env})")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from vkd_policy import count_parameters, make_head
    from vkd_policy.paths import shipped_teacher
    from vkd_train.learn.distill import distill
    from vkd_train.launch.ros_eval import evaluate_over_ros

    env = args.env
    task = spec(env)  # an unknown id, no rgb_array render, continuous actions: refused before any work
    teacher = Path(args.teacher) if args.teacher else shipped_teacher(env, 0)
    if not teacher.is_file():
        raise VkdError(f"--teacher {teacher} does not exist",
                       f"pass a teacher checkpoint for {env}, or leave --teacher out for the shipped one")
    from vkd_policy import load_policy
    from vkd_train.learn.evaluation import check_env_id

    # a damaged, foreign or wrong-env teacher: refused before the output folder is made
    check_env_id(load_policy(teacher, expect_head="teacher", expect_actions=task.n_actions), task.id, teacher, env)
    out = Path(args.out) if args.out else Path("runs/demo") / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    bag = out / "bag"
    t0 = time.monotonic()
    total = 4
    _step(1, total, f"record {args.episodes} teacher episodes over ROS 2 into {bag}")
    import subprocess
    import sys

    rec = subprocess.call([sys.executable, "-m", "vkd_train.cli", "record", "--teacher", str(teacher), "--env", env,
                           "--episodes", str(args.episodes), "--seed", str(args.seed), "--out", str(bag)])
    if rec != 0:
        raise VkdError("recording failed", "see the recorder's message above")
    _step(2, total, "distil an Angle VQC head and a Classical D8 control from the bag")
    results = {}
    for head in ("angle", "d8"):
        cfg = {"bag": [str(bag)], "head": head, "budget": None, "temperature": 2.0, "epochs": args.epochs,
               "batch_size": 256, "lr": None, "lr_circuit": None, "seed": args.seed, "eval_every": args.epochs, "eval_episodes": 10,
               "eval_seed": 1_000_000, "backend": "fused", "out": str(out / head), "teacher": str(teacher), "threads": 1}
        results[head] = distill(cfg)
        r = results[head]
        print(f"  {head}: in-process check {r['final']:.1f} after {r['train_seconds']:.1f} s of training", flush=True)
    _step(3, total, f"deploy teacher, Angle and D8 with env_node + head_node, {args.deploy_episodes} episodes each")
    rows = []
    n_actions = actions_of(env)
    for name, head, ckpt in (("teacher", "teacher", None), ("Angle VQC (8Q)", "angle", out / "angle" / "final.pt"),
                             ("Classical (D8)", "d8", out / "d8" / "final.pt")):
        r = evaluate_over_ros(env, head, teacher, ckpt, episodes=args.deploy_episodes, seed=args.seed + 500,
                              progress=True)
        params = count_parameters(make_head(head, n_actions)) if head != "teacher" else 512 * n_actions + n_actions
        rows.append({"name": name, "head": head, "mean": r["mean"], "returns": r["returns"], "params": params,
                     "train_s": results[head]["train_seconds"] if head in results else None,
                     "steps_per_s": r["steps_per_s"]})
        print(f"  {name}: {r['mean']:.1f} ({r['steps_per_s']:.0f} lockstep steps/s)", flush=True)
    _step(4, total, "summary")
    print(f"\n{'policy':18s} {'return over ROS':>16s} {'head params':>12s} {'training':>10s}")
    for r in rows:
        train = "—" if r["train_s"] is None else f"{r['train_s']:.1f} s"
        print(f"{r['name']:18s} {r['mean']:16.1f} {r['params']:12d} {train:>10s}")
    plot(rows, out / "demo.png", env)
    (out / "demo.json").write_text(json.dumps(rows, indent=2))
    print(f"\nplot: {out / 'demo.png'}; details: {out}/ (bag, heads, result.json); "
          f"{time.monotonic() - t0:.0f} s in all")
    return 0
