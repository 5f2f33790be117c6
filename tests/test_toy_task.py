"""A task vkd does not ship, end to end: ``tests/toyenv.py`` (registered by this test's module path,
``toyenv:ToyReach-v0``) goes through ``vkd teacher`` (staged, small budget), ``vkd record`` (env_node and
the recorder over ROS 2), ``vkd distill`` and a ``vkd launch`` episode served by head_node, with no vkd
code that knows it. The launched episodes take the steps in-process evaluation takes for the same seeds
(the toy's episodes end when the dot reaches the target, so the lengths follow the policy's frames).
Bad tasks (unknown id, continuous actions, no rgb_array render) are refused by every command before work."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
VKD = [sys.executable, "-m", "vkd_train.cli"]
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH", "")) if p))
TOY = "toyenv:ToyReach-v0"


def vkd(*args, timeout=600):
    done = subprocess.run([*VKD, *args], capture_output=True, text=True, timeout=timeout, env=ENV)
    return done


@pytest.mark.ros
@pytest.mark.slow
def test_a_task_vkd_does_not_ship_goes_from_teacher_to_head_node(tmp_path):
    teacher = tmp_path / "teacher.pt"
    done = vkd("teacher", "--env", TOY, "--route", "staged", "--state-steps", "10000", "--rounds", "1", "--updates", "200",
               "--finetune-steps", "0", "--out", str(teacher), "--threads", "1", "--eval-episodes", "20")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    final = [json.loads(line) for line in open(str(teacher) + ".work/log.jsonl") if '"done"' in line][-1]
    assert final["eval_mean"] > 0.0, final  # a random walk mostly times out at -2.0
    done = vkd("record", "--teacher", str(teacher), "--env", TOY, "--episodes", "12", "--out", str(tmp_path / "bag"))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    info = vkd("bag", "info", str(tmp_path / "bag"), "--json")
    assert json.loads(info.stdout)["episodes"] == 12, info.stdout[-2000:]
    done = vkd("distill", "--bag", str(tmp_path / "bag"), "--head", "d8", "--epochs", "8", "--eval-every", "8",
               "--eval-episodes", "10", "--out", str(tmp_path / "d8"))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert f"d8 on {TOY}" in done.stdout
    done = vkd("launch", "--env", TOY, "--head", "d8", "--head-checkpoint", str(tmp_path / "d8/best.pt"), "--teacher",
               str(teacher), "--episodes", "3", "--seed", "7", timeout=300)  # on the worker's own domain (conftest)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    served = [(float(r), int(n)) for r, n in re.findall(r"episode \d+: return (-?[\d.]+), (\d+) steps", done.stdout)]
    assert len(served) == 3, done.stdout
    from vkd_policy import load_policy
    from vkd_train.learn.evaluation import evaluate

    sys.path.insert(0, str(TESTS))
    policy = load_policy(tmp_path / "d8/best.pt", teacher=teacher)
    ref = evaluate(policy.act, TOY, 3, 7)
    assert [n for _, n in served] == ref["lengths"], (served, ref)
    assert all(abs(r - want) <= 0.051 for (r, _), want in zip(served, ref["returns"])), (served, ref)
    assert len(set(ref["lengths"])) > 1, "the episodes must differ (the policy acts on what it sees)"


@pytest.mark.parametrize("env,message", [("Nope-v0", "unknown env 'Nope-v0'"), ("Pendulum-v1", "Discrete(n)"),
                                         ("toyenv:ToyNoRender-v0", "rgb_array")])
def test_a_task_vkd_cannot_serve_is_refused_by_every_command_before_work(env, message, tmp_path):
    teacher = str(Path(__file__).resolve().parents[1] / "models/teachers/cartpole_seed0.pt")
    for args in (["teacher", "--env", env, "--out", str(tmp_path / "t.pt")],
                 ["evaluate", "--policy", teacher, "--env", env],
                 ["record", "--teacher", teacher, "--env", env, "--episodes", "1", "--out", str(tmp_path / "bag")],
                 ["finetune", "--student", teacher, "--env", env, "--out", str(tmp_path / "ft")]):
        done = vkd(*args, timeout=120)
        assert done.returncode == 2, (args, done.stdout[-2000:], done.stderr[-2000:])
        assert message in done.stderr and "Traceback" not in done.stderr, (args, done.stderr)
    assert not any(tmp_path.iterdir()), list(tmp_path.iterdir())
