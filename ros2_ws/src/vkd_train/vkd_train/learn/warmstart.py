"""``vkd warmstart CONFIG --jobs N``: the warm-start experiment, a resumable grid of ``vkd finetune`` runs.

The grid is envs x teacher seeds x heads x starts x replicas. A start is a KD budget whose distilled
student the budget study wrote (``students``: a path template with ``{env}``, ``{teacher_seed}``,
``{head}``, ``{budget}``; the study's replica 0), or ``random``: a freshly initialised head of that
kind on the same teacher's frozen encoder. A replica is the fine-tuning seed. Every run writes
``OUT/<env>/teacher<N>/<head>/start<S>/rep<R>/result.json`` (and its checkpoints); runs with a
result are skipped, failed runs are retried once and listed in ``OUT/failures.json``, as in
:mod:`vkd_train.learn.sweep` (whose executors run these too).

``vkd report OUT --out DIR`` then draws return against RL env steps per start (mean and 95 % CI
over teachers x replicas), and tabulates the env steps each start needed to reach the solved
threshold (:func:`report`).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from vkd_env.errors import VkdError
from vkd_train.learn import sweep


@dataclass(frozen=True)
class Run:
    env: str
    teacher_seed: int
    head: str
    start: str  # a KD budget ("1000") or "random"
    replica: int

    def out(self, root: Path) -> Path:
        return root / self.env / f"teacher{self.teacher_seed}" / self.head / f"start{self.start}" / f"rep{self.replica}"


def load_config(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise VkdError(f"warm-start config {path} not found", "see configs/finetune_warmstart.yaml for the format")
    try:
        cfg = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise VkdError(f"{path} is not valid YAML: {error}", "fix the file") from None
    missing = [k for k in ("envs", "teacher_seeds", "heads", "starts", "students", "steps", "out") if k not in cfg]
    if missing:
        raise VkdError(f"{path} lacks {', '.join(missing)}", "see configs/finetune_warmstart.yaml for the format")
    bad = [s for s in cfg["starts"] if str(s) != "random" and not str(s).isdigit()]
    if bad:
        raise VkdError(f"{path}: starts {bad} are neither KD budgets nor 'random'", "e.g. starts: [1000, 4000, random]")
    steps = cfg["steps"]
    if not isinstance(steps, dict) or set(cfg["envs"]) - set(steps):
        raise VkdError(f"{path}: steps must give the RL env steps of every env ({', '.join(cfg['envs'])})",
                       "e.g. steps: {cartpole: 20480, acrobot: 40960}")
    cfg.setdefault("replicas", [0])
    cfg.setdefault("teachers", "models/teachers/{env}_seed{teacher_seed}.pt")
    cfg["finetune"] = dict(cfg.get("finetune") or {})
    return cfg


def grid(cfg: dict) -> list[Run]:
    return [Run(e, int(t), h, str(s), int(r)) for e in cfg["envs"] for t in cfg["teacher_seeds"] for h in cfg["heads"]
            for s in cfg["starts"] for r in cfg["replicas"]]


def finetune_config(run: Run, cfg: dict) -> dict:
    from vkd_train.learn import finetune as ft

    teacher = sweep._resolve(cfg["teachers"], env=run.env, teacher_seed=run.teacher_seed)
    conf = {**ft.DEFAULTS, **cfg["finetune"], "env": run.env, "seed": run.replica, "steps": int(cfg["steps"][run.env]),
            "out": str(run.out(sweep._root(cfg))), "teacher": str(teacher), "student": None, "random_head": None}
    if run.start == "random":
        conf["random_head"] = run.head
    else:
        student = sweep._resolve(cfg["students"], env=run.env, teacher_seed=run.teacher_seed, head=run.head,
                                 budget=run.start)
        if not student.is_file():
            raise VkdError(f"the {run.start}-step student {student} does not exist",
                           "run the budget study first (vkd sweep configs/paper_budget.yaml)")
        conf["student"] = str(student)
    return conf


def run_one(run: Run, cfg: dict) -> dict:
    from vkd_train.learn.finetune import finetune

    if (run.out(sweep._root(cfg)) / "result.json").is_file():
        return {"run": run.__dict__, "status": "skipped"}
    start = time.perf_counter()
    r = finetune(finetune_config(run, cfg), progress=False)
    return {"run": run.__dict__, "status": "done", "selected": r["final"], "seconds": time.perf_counter() - start}


def _attempt(run: Run, cfg: dict) -> dict:
    import traceback

    try:
        return run_one(run, cfg)
    except Exception as error:  # noqa: BLE001 - reported per run, retried once
        return {"run": run.__dict__, "status": "failed", "error": f"{type(error).__name__}: {error}",
                "traceback": traceback.format_exc()}


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    cfg = load_config(args.config)
    root = sweep._root(cfg)
    runs = grid(cfg)
    todo = [r for r in runs if not (r.out(root) / "result.json").is_file()]
    for r in todo:  # every student exists before the first step
        finetune_config(r, cfg)
    print(f"[warmstart] {len(runs)} runs in {root}: {len(runs) - len(todo)} done, {len(todo)} to run "
          f"({args.executor}, {args.jobs} jobs)", flush=True)
    root.mkdir(parents=True, exist_ok=True)
    (root / "warmstart.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    failures, start = [], time.perf_counter()
    with tqdm(total=len(todo), desc="warmstart", unit="run") as bar:
        for status in sweep.execute(todo, cfg, args.executor, args.jobs, args.ray_address, worker=_attempt):
            if status["status"] == "failed":
                failures.append(status)
                tqdm.write(f"[warmstart] FAILED {status['run']}: {status['error']}")
            else:
                bar.set_postfix(last=f"{status['run']['head']}/{status['run']['start']}={status.get('selected', 0):.1f}")
            bar.update(1)
    wall = time.perf_counter() - start
    with open(root / "warmstart_log.jsonl", "a") as f:
        f.write(json.dumps({"finished": time.time(), "ran": len(todo), "failed": len(failures), "wall_s": wall,
                            "jobs": args.jobs}) + "\n")
    (root / "failures.json").write_text(json.dumps(failures, indent=2))
    if failures:
        print(f"[warmstart] {len(failures)} runs failed after a retry; see {root / 'failures.json'}", file=sys.stderr)
        return 1
    print(f"[warmstart] all {len(runs)} runs have results in {root} ({wall / 60:.1f} min this time); "
          f"curves: vkd report {root} --out DIR")
    return 0


# ------------------------------------------------------------------------------------------ report
def is_finetune_result(r: dict) -> bool:
    return "curve" in r and "steps_to_threshold" in r


def collect(root: Path) -> list[dict]:
    rows = []
    for f in sorted(root.rglob("result.json")):
        r = json.loads(f.read_text())
        if not is_finetune_result(r):
            continue
        parts = {p[:5]: p for p in f.parts if p.startswith(("teach", "start"))}
        start = parts.get("start", "start?")[5:]
        teacher = int(parts["teach"][7:]) if parts.get("teach", "")[7:].isdigit() else None
        rows.append({**r, "start_kind": start, "teacher_seed": teacher, "replica": r["config"]["seed"], "file": str(f)})
    return rows


def _start_label(s: str) -> str:
    return "random head" if s == "random" else f"KD {int(s) // 1000}k student" if s.isdigit() else s


def _order(s: str) -> float:
    return float("inf") if not s.isdigit() else int(s)


def report(root: Path, out: Path) -> dict:
    """``finetune.md`` / ``finetune.csv`` (return at the start and the end, env steps to the threshold)
    and ``finetune.png`` (curves with 95 % CI bands over teachers x replicas)."""
    from vkd_train.learn.report import ENV_LABELS, LABELS, THRESHOLDS, _envs, _write_csv, cluster_ci

    rows = collect(root)
    if not rows:
        raise VkdError(f"no fine-tuning result.json under {root}", "run `vkd warmstart CONFIG` first")
    out.mkdir(parents=True, exist_ok=True)
    table = []
    groups = defaultdict(list)
    for r in rows:
        groups[(r["env"], r["head"], r["start_kind"])].append(r)
    for (env, head, start), rs in sorted(groups.items(), key=lambda kv: (_envs(rows).index(kv[0][0]),
                                                                         list(LABELS).index(kv[0][1]), _order(kv[0][2]))):
        def ci(key):
            by = defaultdict(list)
            for r in rs:
                by[r["teacher_seed"]].append(key(r))
            vals = [v for vs in by.values() for v in vs]
            return float(np.mean(vals)), *cluster_ci(by)

        s_mean, s_lo, s_hi = ci(lambda r: r["curve"][0]["mean"])
        f_mean, f_lo, f_hi = ci(lambda r: r["final"])
        reached = [r["steps_to_threshold"] for r in rs]
        hit = [x for x in reached if x is not None]
        table.append({"env": env, "head": head, "start": start, "n": len(rs), "start_mean": s_mean, "start_ci_low": s_lo,
                      "start_ci_high": s_hi, "final_mean": f_mean, "final_ci_low": f_lo, "final_ci_high": f_hi,
                      "reached": len(hit), "steps_to_threshold_median": float(np.median(hit)) if hit else None,
                      "steps_to_threshold_max": max(hit) if hit else None, "env_steps": rs[0]["env_steps"],
                      "env_steps_per_s_median": float(np.median([r["env_steps_per_s"] for r in rs]))})
    _write_csv(out / "finetune.csv", table)
    lines = ["| Environment | Variant | Start | n | Return at start (95% CI) | After RL (95% CI) | Reached threshold | "
             "Env steps to threshold (median, max) | Env steps/s (median) |", "|---|---|---|---|---|---|---|---|---|"]
    for t in table:
        steps = "—" if t["steps_to_threshold_median"] is None else \
            f"{t['steps_to_threshold_median']:.0f}, {t['steps_to_threshold_max']:.0f}"
        lines.append(f"| {ENV_LABELS.get(t['env'], t['env'])} | {LABELS[t['head']]} | {_start_label(t['start'])} | {t['n']} | "
                     f"{t['start_mean']:.1f} [{t['start_ci_low']:.1f}, {t['start_ci_high']:.1f}] | "
                     f"{t['final_mean']:.1f} [{t['final_ci_low']:.1f}, {t['final_ci_high']:.1f}] | {t['reached']}/{t['n']} | "
                     f"{steps} | {t['env_steps_per_s_median']:.0f} |")
    md = "\n".join(lines)
    (out / "finetune.md").write_text(md + "\n")
    figure(rows, out / "finetune.png", ENV_LABELS, LABELS, THRESHOLDS, _envs(rows), cluster_ci)
    page = ["# Warm start: PPO from distilled students", "", f"From {len(rows)} `vkd finetune` runs under `{root}`.", "",
            md, "", "Return at start: the curve's first point (greedy, before any update); after RL: the final evaluation. "
            "Env steps to threshold: the first curve point whose greedy return reaches the solved threshold "
            "(runs that never did are left out of the median and counted in 'Reached'). 95 % CI: cluster bootstrap "
            "over teachers.", "", "![finetune.png](finetune.png)"]
    (out / "report.md").write_text("\n".join(page) + "\n")
    return {"runs": len(rows), "table": table, "markdown": md}


def figure(rows, path: Path, env_labels, labels, thresholds, envs, cluster_ci) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    heads = [h for h in labels if any(r["head"] == h for r in rows)]
    fig, axes = plt.subplots(len(heads), len(envs), figsize=(5.5 * len(envs), 3.6 * len(heads)), squeeze=False)
    for i, head in enumerate(heads):
        for j, env in enumerate(envs):
            ax = axes[i][j]
            for start in sorted({r["start_kind"] for r in rows}, key=_order):
                rs = [r for r in rows if r["env"] == env and r["head"] == head and r["start_kind"] == start]
                if not rs:
                    continue
                xs = [e["env_steps"] for e in rs[0]["curve"]]
                means, lows, highs = [], [], []
                for k in range(len(xs)):
                    by = defaultdict(list)
                    for r in rs:
                        if k < len(r["curve"]):
                            by[r["teacher_seed"]].append(r["curve"][k]["mean"])
                    vals = [v for vs in by.values() for v in vs]
                    lo, hi = cluster_ci(by)
                    means.append(np.mean(vals)), lows.append(lo), highs.append(hi)
                line = ax.plot(xs, means, marker=".", label=_start_label(start))[0]
                if not any(np.isnan(lows)):
                    ax.fill_between(xs, lows, highs, alpha=0.2, color=line.get_color(), lw=0)
            ax.axhline(thresholds[env], ls="--", color="grey", lw=1, label=f"solved ({thresholds[env]:g})")
            ax.set_title(f"{env_labels.get(env, env)}: {labels[head]}")
            ax.set_xlabel("PPO env steps")
            ax.set_ylabel("greedy return (mean, 95 % CI)")
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
