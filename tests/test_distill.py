"""Distillation: the KD loss, determinism, result.json contents, and refusals."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from models import make_models
from vkd_train.bags.provenance import file_sha256
from vkd_train.learn.distill import kd_loss

VKD = str(Path(sys.executable).parent / "vkd")


def test_kd_loss_is_t_squared_times_mean_kl():
    zs, zt = torch.randn(5, 3), torch.randn(5, 3)
    T = 2.5
    p, q = torch.softmax(zt / T, 1), torch.softmax(zs / T, 1)
    expected = T * T * (p * (p.log() - q.log())).sum(1).mean()
    torch.testing.assert_close(kd_loss(zs, zt, T), expected)
    assert float(kd_loss(zt, zt, T)) == pytest.approx(0.0, abs=1e-6)


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    home = make_models(tmp_path_factory.mktemp("home"), env="acrobot")
    out = tmp_path_factory.mktemp("bags") / "acro"
    teacher = home / "models/teachers/acrobot_seed0.pt"
    done = subprocess.run([VKD, "record", "--teacher", str(teacher), "--env", "acrobot", "--episodes", "6",
                           "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return out, teacher


def _distill(bag, out, head, seed=0, extra=()):
    done = subprocess.run([VKD, "distill", "--bag", str(bag), "--head", head, "--epochs", "2", "--eval-every", "1",
                           "--eval-episodes", "2", "--seed", str(seed), "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    return json.loads((out / "result.json").read_text())


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("head,threads", [("d8", "1"), ("angle", "1"), ("amplitude", "2")])
def test_distill_writes_a_complete_deterministic_result(bag, tmp_path, head, threads):
    path, teacher = bag
    a = _distill(path, tmp_path / "a", head, extra=("--threads", threads))
    b = _distill(path, tmp_path / "b", head, extra=("--threads", threads))
    for key in ("selected", "final", "best", "drift", "losses", "head_parameters"):
        assert a[key] == b[key], key
    assert a["selected"] == max(a["final"], a["best"]) and math.isclose(a["drift"], a["selected"] - a["final"])
    assert len(a["evaluations"]) == 2 and all(len(e["returns"]) == 2 for e in a["evaluations"])
    assert a["head_parameters"] == {"d8": 4875, "angle": 4163, "amplitude": 66}[head]
    assert a["reduction_vs_d512"] == pytest.approx(100 * (1 - a["head_parameters"] / 33027))
    assert a["dataset"]["sha256"] and a["teacher"]["encoder_sha256"]
    assert (a["quantum_seconds"] > 0) == (head != "d8") and 0 <= a["quantum_fraction"] <= 1
    assert (tmp_path / "a" / "best.pt").is_file() and (tmp_path / "a" / "final.pt").is_file()
    from vkd_policy import load_policy

    student = load_policy(tmp_path / "a" / "final.pt", teacher=teacher)
    assert student.metadata["head"] == head
    if threads == "1":  # another seed trains another head (the one-thread runs; the d8 and angle cases)
        c = _distill(path, tmp_path / "c", head, seed=1, extra=("--threads", threads))
        assert c["losses"] != a["losses"]
    else:  # the C kernels split over threads: the same training up to float rounding
        one = _distill(path, tmp_path / "one", head, extra=("--threads", "1"))
        assert one["losses"] == pytest.approx(a["losses"], rel=1e-4)


@pytest.mark.ros
@pytest.mark.slow
def test_distill_refuses_a_teacher_that_did_not_record_the_bag(bag, tmp_path):
    path, _ = bag
    other = make_models(tmp_path / "other", env="acrobot", seed=5) / "models/teachers/acrobot_seed0.pt"
    done = subprocess.run([VKD, "distill", "--bag", str(path), "--head", "d8", "--teacher", str(other),
                           "--out", str(tmp_path / "x"), "--epochs", "1"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "sha256 differs" in done.stderr and "Traceback" not in done.stderr


@pytest.mark.ros
@pytest.mark.slow
def test_distillation_learns_and_best_pt_is_the_best_evaluation_s_checkpoint(bag, tmp_path):
    """Loss falls, agreement with the recorded teacher rises from the untrained head's, and best.pt /
    final.pt are exactly the checkpoints whose evaluations result.json reports."""
    from vkd_policy import load_policy, make_head
    from vkd_policy.policy import Policy
    from vkd_train.learn.agreement import agreement
    from vkd_train.learn.evaluation import evaluate

    path, teacher = bag
    r = _distill(path, tmp_path / "run", "d8", extra=("--epochs", "30", "--eval-every", "5", "--eval-episodes", "3"))
    losses = r["losses"]
    assert len(losses) == 30 and losses[-1] < 0.5 * losses[0], losses
    torch.manual_seed(0)
    teacher_policy = load_policy(teacher)
    untrained = Policy(teacher_policy.encoder, make_head("d8", 3), teacher_policy.metadata)
    before = agreement(path, untrained)["agreement"]
    after = agreement(path, load_policy(tmp_path / "run" / "final.pt", teacher=teacher))["agreement"]
    assert after >= 0.8 and after > before + 0.2, (before, after)
    # selection: best is the best evaluation, and best.pt / final.pt give exactly those evaluations again
    evals = r["evaluations"]
    assert r["best"] == max(e["mean"] for e in evals) and r["final"] == evals[-1]["mean"]
    best_eval = next(e for e in evals if e["epoch"] == r["best_epoch"])
    for name, want in (("best.pt", best_eval), ("final.pt", evals[-1])):
        policy = load_policy(tmp_path / "run" / name, teacher=teacher)
        again = evaluate(policy.act, "acrobot", episodes=3, seed=r["config"]["eval_seed"])
        assert again["returns"] == want["returns"], name
    assert len({tuple(e["returns"]) for e in evals}) > 1  # the evaluations differ: the selection chose


@pytest.mark.ros
@pytest.mark.slow
def test_init_starts_from_a_heads_weights_and_refuses_one_that_does_not_fit(bag, tmp_path):
    """--init: with learning rates of 1e-300 (no step moves a weight) the head that comes out is the one that went
    in (the angle head: circuit, read-out and bottleneck); without --init it is not. A head of
    another kind, or of another task, is refused by name (exit 2, no traceback, nothing written)."""
    from vkd_policy import checkpoint

    path, _teacher = bag
    frozen = ("--epochs", "1", "--lr", "1e-300", "--lr-circuit", "1e-300")
    for head in ("angle",):
        _distill(path, tmp_path / f"{head}-base", head, seed=1, extra=("--epochs", "1"))
        start = tmp_path / f"{head}-base" / "final.pt"
        again = _distill(path, tmp_path / f"{head}-again", head, seed=2, extra=(*frozen, "--init", str(start)))
        fresh = _distill(path, tmp_path / f"{head}-fresh", head, seed=2, extra=frozen)
        assert again["config"]["init"] == str(start)
        before = checkpoint.load(start).head
        after = checkpoint.load(tmp_path / f"{head}-again" / "final.pt").head
        other = checkpoint.load(tmp_path / f"{head}-fresh" / "final.pt").head
        assert before.keys() == after.keys()
        assert all(torch.equal(before[k], after[k]) for k in before), head
        assert not all(torch.equal(before[k], other[k]) for k in before), head
    assert again["config"]["init_sha256"] == file_sha256(start)
    other_task = make_models(tmp_path / "cart", env="cartpole", heads=("angle",)) / "models/heads/cartpole_seed0_angle.pt"
    for start, message in ((tmp_path / "angle-base" / "final.pt", "holds a 'angle' head, not 'amplitude'"),
                           (_teacher, "holds a 'teacher' head"), (tmp_path / "angle-base", "is a folder"),
                           ("", "--init is empty"), (other_task, "has 2 actions, the bags' task 3"),
                           (tmp_path / "missing.pt", "does not exist")):
        out = tmp_path / f"x{abs(hash(message))}"
        kind = "amplitude" if "'amplitude'" in message else "angle"
        done = subprocess.run([VKD, "distill", "--bag", str(path), "--head", kind, "--epochs", "1", "--init", str(start),
                               "--out", str(out)], capture_output=True, text=True, timeout=300)
        assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr, done.stderr
        assert not out.exists() if message != "has 2 actions, the bags' task 3" else \
            not (out / "result.json").exists()  # the task is known once the bag is read


@pytest.mark.ros
@pytest.mark.slow
def test_noise_aware_distillation_trains_and_evaluates_through_the_read_out(bag, tmp_path):
    """--shots/--noise: the head trains with the shot estimate of the noisy <Z> forward (and the exact noisy
    gradient back) and is evaluated with that read-out, deterministically per seed, and says so in result.json;
    the noise-free run of the same seed is another training. A classical head or a bad spec is refused before
    the bag is read (exit code 2, no traceback)."""
    path, teacher = bag
    noisy_args = ("--epochs", "1", "--noise", "depol=0.05,depol2=0.05", "--shots", "16")
    plain = _distill(path, tmp_path / "plain", "angle", extra=("--epochs", "1"))
    a = _distill(path, tmp_path / "a", "angle", extra=noisy_args)
    b = _distill(path, tmp_path / "b", "angle", extra=noisy_args)
    assert plain["readout"] == "exact" and a["readout"] == "16 shots, noise depol=0.05,depol2=0.05"
    assert a["config"]["shots"] == 16 and a["config"]["noise"] == "depol=0.05,depol2=0.05"
    assert a["losses"] == b["losses"] and a["evaluations"][0]["returns"] == b["evaluations"][0]["returns"]
    assert a["losses"] != plain["losses"]
    from vkd_policy import load_policy

    student = load_policy(tmp_path / "a" / "final.pt", teacher=teacher)  # a plain head checkpoint; its config says how
    assert student.metadata["config"]["noise"] == "depol=0.05,depol2=0.05"
    for args, message in ((("--head", "d8", "--noise", "depol=0.1"), "d8 is classical"),
                          (("--head", "angle", "--noise", "bogus=1"), "'bogus'"),
                          (("--head", "angle", "--shots", "-3"), "--shots")):
        done = subprocess.run([VKD, "distill", "--bag", str(tmp_path / "no-such-bag"), *args, "--out", str(tmp_path / "x")],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr, done.stderr
        assert not (tmp_path / "x").exists()
