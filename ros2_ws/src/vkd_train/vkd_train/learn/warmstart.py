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
threshold (:func:`vkd_train.learn.report.finetune_report`).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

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
    from vkd_train.learn.finetune import DEFAULTS

    for key, value in cfg["finetune"].items():  # refused here, not in every run
        if key not in DEFAULTS:
            raise VkdError(f"{path}: finetune.{key} is not a vkd finetune setting", f"use one of {', '.join(DEFAULTS)}")
        want = type(DEFAULTS[key])
        ok = isinstance(value, bool) if want is bool else (isinstance(value, (int, float)) and not isinstance(value, bool)
                                                           and (want is float or isinstance(value, int)))
        if not ok or (want is not bool and value < (0 if key in ("ent_coef", "critic_warmup") else 1e-12)) \
                or (key == "minibatch" and value < 2):
            raise VkdError(f"{path}: finetune.{key}={value!r} is not a valid {want.__name__}"
                           + (" (write floats like 3.0e-4: YAML reads 3e-4 as a string)" if isinstance(value, str) else ""),
                           "fix the value (see `vkd finetune --help`)")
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
    return sweep.attempt(run_one, run, cfg)


def run(args: argparse.Namespace) -> int:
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
    code, wall = sweep.drive(todo, cfg, args, root, "warmstart", _attempt)
    if code == 0:
        print(f"[warmstart] all {len(runs)} runs have results in {root} ({wall / 60:.1f} min this time); "
              f"curves: vkd report {root} --out DIR")
    return code
