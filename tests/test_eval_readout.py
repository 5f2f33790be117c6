"""``vkd evaluate --shots/--noise/--device-model`` (a VQC head evaluated as the device would answer, the
read-out head_node's parameters of the same names set) and ``vkd bench readout`` (its cost against the exact
evaluation, side by side)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VKD = str(Path(sys.executable).parent / "vkd")
ANGLE = str(ROOT / "models/heads/cartpole_seed0_angle.pt")


def _evaluate(*extra: str) -> dict:
    done = subprocess.run([VKD, "evaluate", "--policy", ANGLE, "--env", "cartpole", "--episodes", "3", "--seed", "4",
                           "--json", *extra], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout)


def test_evaluate_with_shots_is_seeded_and_is_not_the_exact_evaluation():
    exact = _evaluate()
    one, again = _evaluate("--shots", "1"), _evaluate("--shots", "1")
    for r in (exact, one, again):
        r.pop("wall_s"), r.pop("steps_per_s")
    assert exact["readout"] == "exact" and one["readout"] == "1 shots"
    assert one == again  # the shots come from a generator seeded --seed
    # one shot per <Z> makes each logit a sum of +-1 draws: the greedy actions follow the draws, not the frames
    assert one["returns"] != exact["returns"], (one, exact)
    noisy = _evaluate("--noise", "depol=0.2,depol2=0.2")
    assert noisy["readout"].startswith("noise depol=0.2") and noisy["returns"] != exact["returns"]


@pytest.mark.parametrize("args,message", [
    (["--shots", "-1"], "--shots: -1 must be at least 0"),
    (["--noise", "depol=2"], "must be a probability in [0, 1]"),
    (["--device-model", "FakeNowhere"], "FakeNowhere"),
])
def test_a_bad_readout_is_refused_by_name_before_the_evaluation(args, message):
    done = subprocess.run([VKD, "evaluate", "--policy", ANGLE, "--env", "cartpole", "--episodes", "1", *args],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr, done.stderr
    assert "ep/s" not in done.stderr  # refused before any episode ran (no progress bar)


def test_a_classical_head_says_the_readout_does_not_apply():
    done = subprocess.run([VKD, "evaluate", "--policy", str(ROOT / "models/heads/cartpole_seed0_d8.pt"), "--env",
                           "cartpole", "--episodes", "1", "--shots", "8", "--json"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["readout"].startswith("exact (classical head")


def test_bench_readout_times_both_evaluations_of_each_head_side_by_side():
    done = subprocess.run([VKD, "bench", "readout", "--episodes", "2", "--shots", "16", "--json"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout)
    assert [r["head"] for r in result["rows"]] == ["angle", "amplitude"]
    for r in result["rows"]:
        exact, sampled = r["exact"], r["sampled"]
        assert r["shots"] == 16 and r["episodes"] == 2 and exact["steps"] > 0 and sampled["steps"] > 0
        assert r["ratio_wall"] == pytest.approx(sampled["wall_s"] / exact["wall_s"])
        assert r["ratio_per_step"] == pytest.approx(exact["steps_per_s"] / sampled["steps_per_s"])
    assert result["met"] == all(r["ratio_per_step"] <= result["target"] for r in result["rows"])


def test_bench_readout_refuses_an_env_without_shipped_vqc_heads(tmp_path):
    import os

    (tmp_path / "models").mkdir()  # a checkout with no shipped models
    done = subprocess.run([VKD, "bench", "readout", "--episodes", "1"], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, VKD_HOME=str(tmp_path)))
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert "cartpole_seed0_angle.pt" in done.stderr, done.stderr
