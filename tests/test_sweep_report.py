"""Sweeps (resumable, failures reported, never dropped) and reports (tables, CIs, figures)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from models import make_models

pytestmark = [pytest.mark.ros]

VKD = str(Path(sys.executable).parent / "vkd")


@pytest.mark.slow
def test_sweep_runs_the_grid_resumes_and_reports_failures_then_report_tables(tmp_path):
    for seed in (0, 1):
        home = make_models(tmp_path / f"home{seed}", env="acrobot", heads=(), seed=seed)
        (tmp_path / "teachers").mkdir(exist_ok=True)
        (home / "models/teachers/acrobot_seed0.pt").rename(tmp_path / "teachers" / f"acrobot_seed{seed}.pt")
    cfg = {"envs": ["acrobot"], "teacher_seeds": [0, 1], "heads": ["d8", "angle"], "budgets": ["full", 150],
           "replicas": [0], "teachers": str(tmp_path / "teachers/{env}_seed{teacher_seed}.pt"),
           "bags": str(tmp_path / "bags/{env}_seed{teacher_seed}"), "record": {"steps": 200, "seed": 0},
           "distill": {"epochs": 2, "eval_every": 1, "eval_episodes": 2}, "out": str(tmp_path / "results")}
    conf = tmp_path / "sweep.yaml"
    conf.write_text(yaml.safe_dump(cfg))
    done = subprocess.run([VKD, "sweep", str(conf), "--jobs", "2"], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    results = sorted((tmp_path / "results").rglob("result.json"))
    assert len(results) == 2 * 2 * 2
    again = subprocess.run([VKD, "sweep", str(conf)], capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "8 done, 0 to run" in again.stdout
    # a broken bag: its runs fail, are retried once, and are listed, and the sweep says so
    bag = tmp_path / "bags/acrobot_seed1"
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    for r in (tmp_path / "results/acrobot/teacher1").rglob("result.json"):
        r.unlink()
    broken = subprocess.run([VKD, "sweep", str(conf), "--jobs", "2"], capture_output=True, text=True, timeout=600)
    assert broken.returncode == 1 and "failed after a retry" in broken.stderr
    failures = json.loads((tmp_path / "results/failures.json").read_text())
    assert len(failures) == 4 and all(f["run"]["teacher_seed"] == 1 for f in failures)
    # the report of what exists
    out = tmp_path / "report"
    rep = subprocess.run([VKD, "report", str(tmp_path / "results"), "--out", str(out)], capture_output=True, text=True,
                         timeout=300)
    assert rep.returncode == 0, rep.stderr
    t2 = (out / "table2.md").read_text()
    assert "Acrobot Pixels" in t2 and "Angle VQC (8Q)" in t2 and "Classical (D8)" in t2
    t3 = (out / "table3.md").read_text()
    assert "| 4875 |" in t3 and "| 4163 |" in t3
    assert (out / "budget.png").stat().st_size > 10_000 and (out / "tradeoff.png").stat().st_size > 10_000
    assert (out / "table2.csv").read_text().startswith("env,head,n,selected_mean")
    # a retrained teacher (another file) for a recorded bag: refused before any run, nothing touched
    (tmp_path / "teachers/acrobot_seed1.pt").write_bytes((tmp_path / "teachers/acrobot_seed0.pt").read_bytes())
    before = sorted(p.stat().st_mtime_ns for p in (tmp_path / "results").rglob("*"))
    stale = subprocess.run([VKD, "sweep", str(conf)], capture_output=True, text=True, timeout=300)
    assert stale.returncode != 0 and "recorded by another teacher" in stale.stderr, stale.stdout + stale.stderr
    assert "Traceback" not in stale.stderr and "move" in stale.stderr
    assert sorted(p.stat().st_mtime_ns for p in (tmp_path / "results").rglob("*")) == before


# the sweep's Ray worker, defined in __main__ so Ray pickles it by value: it reports its own niceness
RAY_NICENESS = """
import os
from vkd_train.learn.sweep import execute
statuses = list(execute([0, 1], {}, "ray", 2, worker=lambda run, cfg: {"status": "ok", "nice": os.nice(0)}))
print("nice", os.nice(0), *sorted(s["nice"] for s in statuses))
"""


def test_a_local_ray_is_always_a_new_instance_never_a_running_cluster(monkeypatch):
    """Without --ray-address or RAY_ADDRESS the sweep starts its own Ray (address "local"): with no address,
    ray.init joins a cluster that `ray start` left running, then refuses num_cpus (a ValueError)."""
    import ray
    from vkd_train.learn.sweep import execute

    calls = []

    class Stop(Exception):
        pass

    def fake_init(**kwargs):
        calls.append(kwargs)
        raise Stop

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", fake_init)
    with pytest.raises(Stop):
        next(execute([0], {}, "ray", 3))
    assert calls[0]["address"] == "local" and calls[0]["num_cpus"] == 3, calls
    assert calls[0]["_system_config"] == {"worker_niceness": 0}, calls
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.1:6379")  # a cluster named: joined as it is
    with pytest.raises(Stop):
        next(execute([0], {}, "ray", 3))
    assert calls[1] == {"address": "10.0.0.1:6379", "ignore_reinit_error": True, "log_to_driver": False}, calls


@pytest.mark.slow
def test_a_local_ray_runs_its_workers_at_the_sweep_s_own_priority(tmp_path):
    """Ray starts its workers at nice 15 unless told otherwise; behind any busy process they then starve (two
    runs with the cores loaded: 156 s on Ray against 40 s on the local pool)."""
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    done = subprocess.run([sys.executable, "-c", RAY_NICENESS], capture_output=True, text=True, timeout=300,
                          cwd=tmp_path, env=env)
    assert done.returncode == 0, done.stdout + done.stderr
    line = [x for x in done.stdout.splitlines() if x.startswith("nice ")][-1].split()
    assert line[2:] == [line[1], line[1]], line  # both workers at the driver's niceness


@pytest.mark.slow
def test_the_ray_executor_on_a_local_ray_gives_the_local_pool_s_results(tmp_path):
    import torch

    home = make_models(tmp_path / "home", env="acrobot", heads=(), seed=0)
    results = {}
    for executor in ("local", "ray"):
        cfg = {"envs": ["acrobot"], "teacher_seeds": [0], "heads": ["d8", "angle"], "budgets": ["full"],
               "replicas": [0], "teachers": str(home / "models/teachers/{env}_seed{teacher_seed}.pt"),
               "bags": str(tmp_path / "bags/{env}_seed{teacher_seed}"), "record": {"steps": 150, "seed": 0},
               "distill": {"epochs": 2, "eval_every": 1, "eval_episodes": 4}, "out": str(tmp_path / executor)}
        conf = tmp_path / f"{executor}.yaml"
        conf.write_text(yaml.safe_dump(cfg))
        done = subprocess.run([VKD, "sweep", str(conf), "--executor", executor, "--jobs", "2"],
                              capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, done.stdout + done.stderr
        results[executor] = {}
        for path in (tmp_path / executor).rglob("result.json"):
            r = json.loads(path.read_text())
            weights = torch.load(path.parent / "final.pt", weights_only=True)["head"]
            results[executor][str(path.parent.relative_to(tmp_path / executor))] = (
                r["selected"], r["final"], [e["returns"] for e in r["evaluations"]],
                {k: v.tolist() for k, v in weights.items()})
    assert len(results["ray"]) == 2 and results["ray"] == results["local"]
