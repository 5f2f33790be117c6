"""``vkd sweep CONFIG.yaml --executor local|ray --jobs N``: a grid of distillations, resumable.

The grid is envs x teacher seeds x heads x budgets x replicas (a replica is a distillation seed).
For each env and teacher seed the KD bag is recorded first if it is missing (``record.steps``
steps of whole episodes, with ``models/teachers/<env>_seed<N>.pt``). Every run writes
``OUT/<env>/teacher<N>/<head>/budget<B>/rep<R>/result.json``; a run whose result exists is skipped,
so rerunning the same command resumes. A run that fails is retried once, then listed in
``OUT/failures.json`` with its error (never silently dropped); the sweep then exits non-zero.

``local`` runs the runs in a process pool of ``--jobs`` workers; ``ray`` submits the same runs as
Ray tasks (``ray.init(address=...)`` from ``--ray-address`` or ``RAY_ADDRESS``, else a local Ray
instance as wide as ``--jobs``), for a cluster. Ray is optional for users (``pip install ray==2.60.0``;
``make setup`` installs it, and a test checks that it gives the local pool's results).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import yaml

from vkd_env.errors import VkdError

DEFAULT_DISTILL = {"epochs": 20, "eval_every": 5, "eval_episodes": 100, "eval_seed": 1_000_000, "temperature": 2.0,
                   "batch_size": 256, "lr": None, "lr_circuit": None, "backend": "fused", "threads": 1}


@dataclass(frozen=True)
class Run:
    env: str
    teacher_seed: int
    head: str
    budget: int | None
    replica: int

    def out(self, root: Path) -> Path:
        return root / self.env / f"teacher{self.teacher_seed}" / self.head / f"budget{self.budget or 'full'}" / f"rep{self.replica}"


def load_config(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise VkdError(f"sweep config {path} not found", "see configs/paper_main.yaml for the format")
    try:
        cfg = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise VkdError(f"{path} is not valid YAML: {error}", "fix the file") from None
    need = ("envs", "teacher_seeds", "heads", "out")
    missing = [k for k in need if k not in (cfg or {})]
    if missing:
        raise VkdError(f"{path} lacks {', '.join(missing)}", "see configs/paper_main.yaml for the format")
    cfg.setdefault("budgets", [None])
    cfg.setdefault("replicas", [0])
    cfg.setdefault("record", {"steps": 32_000, "seed": 0})
    cfg.setdefault("bags", "bags/{env}_seed{teacher_seed}_kd")
    cfg.setdefault("teachers", "models/teachers/{env}_seed{teacher_seed}.pt")
    cfg["distill"] = {**DEFAULT_DISTILL, **(cfg.get("distill") or {})}
    return cfg


def grid(cfg: dict) -> list[Run]:
    return [Run(e, int(t), h, None if b in (None, "full") else int(b), int(r))
            for e in cfg["envs"] for t in cfg["teacher_seeds"] for h in cfg["heads"]
            for b in cfg["budgets"] for r in cfg["replicas"]]


def _root(cfg: dict) -> Path:
    from vkd_policy.paths import repo_root

    p = Path(cfg["out"])
    return p if p.is_absolute() else repo_root() / p


def _resolve(template: str, **kw) -> Path:
    from vkd_policy.paths import repo_root

    p = Path(template.format(**kw))
    return p if p.is_absolute() else repo_root() / p


def ensure_bags(cfg: dict) -> None:
    """Record the KD bag of every (env, teacher seed) that does not exist yet; refuse, before any
    run, a bag that another teacher recorded (e.g. after retraining the teachers)."""
    from vkd_train.bags.provenance import file_sha256
    from vkd_train.bags.provenance import read as provenance

    for env in cfg["envs"]:
        for seed in cfg["teacher_seeds"]:
            bag = _resolve(cfg["bags"], env=env, teacher_seed=seed)
            teacher = _resolve(cfg["teachers"], env=env, teacher_seed=seed)
            if (bag / "metadata.yaml").is_file():
                recorded = provenance(bag).get("teacher_sha256")
                if recorded and teacher.is_file() and recorded != file_sha256(teacher):
                    raise VkdError(f"{bag} was recorded by another teacher than {teacher} (sha256 {recorded[:12]}...)",
                                   f"move {bag} away (the sweep then records it again with this teacher), "
                                   "or point `teachers` at the checkpoint that recorded it")
                continue
            if bag.exists():
                raise VkdError(f"{bag} exists but is not a finished bag",
                               f"repair it (`vkd bag repair {bag}`) or remove it, then rerun the sweep")
            cmd = [sys.executable, "-m", "vkd_train.cli", "record", "--teacher", str(teacher), "--env", env,
                   "--steps", str(cfg["record"]["steps"]), "--seed", str(cfg["record"].get("seed", 0)),
                   "--out", str(bag)]
            print(f"[sweep] recording {bag} ({cfg['record']['steps']} steps)", flush=True)
            if subprocess.call(cmd) != 0:
                raise VkdError(f"recording {bag} failed", "see the recorder's message above")


def run_one(run: Run, cfg: dict) -> dict:
    """One distillation (in a worker process); returns a small status record."""
    from vkd_train.learn.distill import distill

    out = run.out(_root(cfg))
    if (out / "result.json").is_file():
        return {"run": run.__dict__, "status": "skipped"}
    d = cfg["distill"]
    conf = {"bag": [str(_resolve(cfg["bags"], env=run.env, teacher_seed=run.teacher_seed))], "head": run.head,
            "budget": run.budget, "seed": run.replica, "out": str(out), "teacher": None, **d}
    start = time.perf_counter()
    r = distill(conf, progress=False)
    return {"run": run.__dict__, "status": "done", "selected": r["selected"], "seconds": time.perf_counter() - start}


def attempt(one, run, cfg: dict) -> dict:
    """``one(run, cfg)``, its exception reported as a failed status (retried once by :func:`execute`)."""
    try:
        return one(run, cfg)
    except Exception as error:  # noqa: BLE001 - reported per run, retried once
        return {"run": run.__dict__, "status": "failed", "error": f"{type(error).__name__}: {error}",
                "traceback": traceback.format_exc()}


def _attempt(run: Run, cfg: dict) -> dict:
    return attempt(run_one, run, cfg)


def execute(runs: list, cfg: dict, executor: str, jobs: int, ray_address: str | None = None, worker=None):
    """Yield each run's status as it finishes (failed runs get one retry). ``worker(run, cfg)`` does one
    run and returns its status (default: one distillation; :mod:`vkd_train.learn.warmstart` passes its own)."""
    worker = worker or _attempt
    if executor == "local":
        with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
            pending = {pool.submit(worker, r, cfg): (r, 0) for r in runs}
            while pending:
                for fut in as_completed(list(pending)):
                    run, tries = pending.pop(fut)
                    status = fut.result()
                    if status["status"] == "failed" and tries == 0:
                        pending[pool.submit(worker, run, cfg)] = (run, 1)
                        continue
                    yield status
                    break
        return
    try:
        import ray
    except ImportError:
        raise VkdError("--executor ray needs Ray", "pip install ray==2.60.0 (or use --executor local)") from None
    address = ray_address or os.environ.get("RAY_ADDRESS")
    started_here = not ray.is_initialized()
    if address:
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    else:  # a new local Ray instance, as wide as --jobs (address "local": never a cluster `ray start` left
        # running, which ray.init would join and then refuse num_cpus for); its workers at the sweep's own
        # priority, not Ray's nice 15, which starves them behind any busy process (2 runs took 156 s on ray,
        # 40 s on the local pool, with the cores loaded)
        ray.init(address="local", num_cpus=max(1, jobs), ignore_reinit_error=True, include_dashboard=False,
                 log_to_driver=False, _system_config={"worker_niceness": 0})
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(worker)
        pending = {task.remote(r, cfg): (r, 0) for r in runs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            run, tries = pending.pop(ref)
            try:
                status = ray.get(ref)
            except Exception as error:  # noqa: BLE001 - a worker that died: reported like a failed run
                status = {"run": run.__dict__, "status": "failed", "error": f"ray: {type(error).__name__}: {error}"}
            if status["status"] == "failed" and tries == 0:
                pending[task.remote(run, cfg)] = (run, 1)
                continue
            yield status
    finally:
        if started_here:
            ray.shutdown()


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if getattr(args, "envs", None):
        cfg["envs"] = [e for e in cfg["envs"] if e in args.envs]
    if getattr(args, "teacher_seeds", None):
        cfg["teacher_seeds"] = [t for t in cfg["teacher_seeds"] if t in args.teacher_seeds]
    root = _root(cfg)
    runs = grid(cfg)
    todo = [r for r in runs if not (r.out(root) / "result.json").is_file()]
    print(f"[sweep] {len(runs)} runs in {root}: {len(runs) - len(todo)} done, {len(todo)} to run "
          f"({args.executor}, {args.jobs} jobs)", flush=True)
    ensure_bags(cfg)  # first: a refused bag leaves the results folder as it was
    root.mkdir(parents=True, exist_ok=True)
    (root / "sweep.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    code, wall = drive(todo, cfg, args, root, "sweep", _attempt)
    if code == 0:
        print(f"[sweep] all {len(runs)} runs have results in {root} ({wall / 60:.1f} min this time); "
              f"tables: vkd report {root} --out DIR")
    return code


def drive(todo: list, cfg: dict, args: argparse.Namespace, root: Path, name: str, worker) -> tuple[int, float]:
    """Run ``todo`` through :func:`execute` with a progress bar; append the wall time to
    ``<root>/<name>_log.jsonl``, list the failures in ``<root>/failures.json``; (exit code, wall s)."""
    from tqdm import tqdm

    failures = []
    start = time.perf_counter()
    with tqdm(total=len(todo), desc=name, unit="run") as bar:
        for status in execute(todo, cfg, args.executor, args.jobs, args.ray_address, worker=worker):
            if status["status"] == "failed":
                failures.append(status)
                tqdm.write(f"[{name}] FAILED {status['run']}: {status['error']}")
            else:
                last = "/".join(str(status["run"][k]) for k in ("head", "start") if k in status["run"])
                bar.set_postfix(last=f"{last}={status.get('selected', 0):.1f}")
            bar.update(1)
    wall = time.perf_counter() - start
    with open(root / f"{name}_log.jsonl", "a") as f:
        f.write(json.dumps({"finished": time.time(), "ran": len(todo), "failed": len(failures), "wall_s": wall,
                            "executor": args.executor, "jobs": args.jobs}) + "\n")
    (root / "failures.json").write_text(json.dumps(failures, indent=2))
    if failures:
        print(f"[{name}] {len(failures)} runs failed after a retry; see {root / 'failures.json'}", file=sys.stderr)
        return 1, wall
    return 0, wall
