"""`vkd robustness`: the shipped Acrobot VQC heads read out with shots, noise and a device model.

What is checked, each able to fail:
* every cell's episode returns are what `vkd evaluate` with the same flags prints (shots, noise), the
  read-out changes them (8 shots and FakeTorino move the amplitude head's returns), the classical reference
  is evaluated once, exactly;
* a rerun resumes (no cell redone, files untouched); a rerun with another seed is refused (a grid never
  mixes two protocols); `vkd report` writes the table, CSV and figure with one row per cell;
* bad configs are refused before any cell, naming the key and the fix, with exit code 2 and no traceback.
"""
from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from vkd_env.errors import VkdError
from vkd_train.learn import robustness as rb

ROOT = Path(__file__).resolve().parents[1]
VKD = [sys.executable, "-m", "vkd_train.cli"]
STUDENTS = str(ROOT / "models/heads/{env}_seed{teacher_seed}_{head}.pt")


def config(tmp_path: Path, over: dict | None = None, **kw) -> Path:
    cfg = {"envs": ["acrobot"], "teacher_seeds": [0], "heads": ["angle", "amplitude"], "students": STUDENTS,
           "shots": [8], "noise": [0.05], "device_models": ["torino"], "episodes": 2, "seed": 11,
           "out": str(tmp_path / "rob"), **(over or {}), **kw}
    path = tmp_path / "rob.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def evaluate_json(capsys, head: str, *flags: str) -> dict:
    """`vkd evaluate ... --json` (its main, in this process: one torch import, not one per call)."""
    from vkd_train.cli.main import main

    capsys.readouterr()
    assert main(["evaluate", "--policy", STUDENTS.format(env="acrobot", teacher_seed=0, head=head), "--env", "acrobot",
                 "--episodes", "2", "--seed", "11", "--json", *flags]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.slow
def test_cells_are_vkd_evaluate_s_numbers_a_rerun_resumes_and_the_report_draws_them(tmp_path, capsys):
    conf = config(tmp_path)
    cmd = [*VKD, "robustness", str(conf), "--jobs", "2"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    root = tmp_path / "rob/acrobot/teacher0"
    files = sorted(root.rglob("result.json"))
    # the reference once (exact), each VQC head at exact, 8 shots, depolarising 0.05, FakeTorino
    assert [str(f.relative_to(root).parent) for f in files] == [
        "amplitude/depol0.05", "amplitude/device-FakeTorino", "amplitude/exact", "amplitude/shots8",
        "angle/depol0.05", "angle/device-FakeTorino", "angle/exact", "angle/shots8", "d8/exact"]
    cell = {str(f.relative_to(root).parent): json.loads(f.read_text()) for f in files}
    for head, name, flags in (("angle", "shots8", ("--shots", "8")), ("amplitude", "exact", ()),
                              ("amplitude", "depol0.05", ("--noise", "depol=0.05,depol2=0.05"))):
        ref = evaluate_json(capsys, head, *flags)
        got = cell[f"{head}/{name}"]
        assert got["returns"] == ref["returns"] and got["lengths"] == ref["lengths"], (head, name)
        assert got["readout"] == ref["readout"] and got["seed"] == 11 and got["episodes"] == 2
    for head in ("angle", "amplitude"):
        assert cell[f"{head}/device-FakeTorino"]["readout"] == "device model FakeTorino (fast route)"
    ref = evaluate_json(capsys, "angle", "--device-model", "FakeTorino")  # the same transpile seed and calibration
    assert cell["angle/device-FakeTorino"]["returns"] == ref["returns"] and ref["readout"] == cell["angle/device-FakeTorino"]["readout"]
    ref = evaluate_json(capsys, "d8")
    assert cell["d8/exact"]["returns"] == ref["returns"] and cell["d8/exact"]["readout"] == "exact"
    # the read-out is really applied: 8 shots and the device model move the amplitude head's episodes
    exact = cell["amplitude/exact"]["lengths"]
    assert cell["amplitude/shots8"]["lengths"] != exact and cell["amplitude/device-FakeTorino"]["lengths"] != exact

    stamps = {f: f.stat().st_mtime_ns for f in files}
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "9 done, 0 to run" in again.stdout, again.stdout + again.stderr
    assert {f: f.stat().st_mtime_ns for f in files} == stamps
    other = subprocess.run([*cmd, "--seed", "12"], capture_output=True, text=True, timeout=300)
    assert other.returncode == 2 and "was evaluated otherwise: seed 11 (now 12)" in other.stderr, other.stderr
    assert "Traceback" not in other.stderr

    rep = subprocess.run([*VKD, "report", str(tmp_path / "rob"), "--out", str(tmp_path / "rep")], capture_output=True,
                         text=True, timeout=300)
    assert rep.returncode == 0, rep.stderr
    md = (tmp_path / "rep/robustness.md").read_text()
    assert md.count("| Acrobot Pixels |") == 9 and "8 shots" in md and "depolarising 0.05" in md and "FakeTorino" in md
    rows = list(csv.DictReader((tmp_path / "rep/robustness.csv").open()))
    amp8 = next(r for r in rows if r["head"] == "amplitude" and r["setting"] == "shots8")
    mean = lambda c: sum(c["returns"]) / len(c["returns"])  # noqa: E731
    assert float(amp8["mean"]) == pytest.approx(mean(cell["amplitude/shots8"]))
    assert float(amp8["change_vs_exact"]) == pytest.approx(mean(cell["amplitude/shots8"]) - mean(cell["amplitude/exact"]))
    assert (tmp_path / "rep/robustness.png").stat().st_size > 20_000
    assert "robustness.png" in (tmp_path / "rep/report.md").read_text()


BAD = [
    ({"heads": ["d8"]}, "heads ['d8'] have no quantum read-out"),
    ({"reference": "angle"}, "reference 'angle' is not a classical head"),
    ({"shots": [0]}, "shots 0 is not a shot count"),
    ({"shots": [True]}, "shots True is not a shot count"),
    ({"shots": [8, 8]}, "shots lists a value twice"),
    ({"noise": [1.5]}, "noise 1.5 is not a depolarising probability"),
    ({"noise": ["lots"]}, "noise 'lots' is not a depolarising probability"),
    ({"device_models": ["FakeNowhere"]}, "unknown device model 'FakeNowhere'"),
    ({"episodes": 0}, "episodes=0 is not a positive integer"),
    ({"teacher_seeds": []}, "teacher_seeds must be a non-empty list"),
    ({"envs": ["NoSuchEnv-v9"]}, "NoSuchEnv-v9"),
    ({"shot": [8]}, "shot is not a robustness setting"),
    ({1: "a", "foo": "b"}, "1, foo is not a robustness setting"),
    ({"teacher_seeds": [0, 0]}, "teacher_seeds lists a value twice"),
    ({"heads": ["angle", "angle"]}, "heads lists a value twice"),
    ({"students": "/tmp/{foo}.pt"}, "is not a path template with {env}"),
    ({"students": "/tmp/{env.pt"}, "is not a path template with {env}"),
    ({"students": 123}, "students must be a path template, not 123"),
    ({"out": None}, "out must be a path, not None"),
    ({"seed": 2 ** 64}, "passes 9223372036854775807"),
    ({"device_models": ["manila"]}, "has 5 qubits; the angle head's circuit needs 8"),
]


@pytest.mark.parametrize("over, message", BAD, ids=[m for _, m in BAD])
def test_a_bad_config_is_refused_naming_the_key(tmp_path, over, message):
    with pytest.raises(VkdError) as error:
        rb.load_config(config(tmp_path, over))
    assert message in str(error.value)


def test_missing_or_mismatched_students_and_bad_files_are_refused_before_any_cell(tmp_path):
    cfg = rb.load_config(config(tmp_path, students=str(tmp_path / "nowhere/{head}.pt")))
    with pytest.raises(VkdError, match="does not exist"):
        rb.check_students(rb.grid(cfg), cfg)
    wrong = str(ROOT / "models/heads/{env}_seed{teacher_seed}_amplitude.pt")  # every "student" an amplitude head: d8 first
    cfg = rb.load_config(config(tmp_path, students=wrong))
    with pytest.raises(VkdError, match="holds a 'amplitude' head for vkd/AcrobotPixels-v0, not a 'd8' head"):
        rb.check_students(rb.grid(cfg), cfg)
    cfg = rb.load_config(config(tmp_path, students=STUDENTS.replace("{env}", "cartpole"), envs=["acrobot"]))
    with pytest.raises(VkdError, match="for vkd/CartPolePixels-v0, not a 'd8' head for vkd/AcrobotPixels-v0"):
        rb.check_students(rb.grid(cfg), cfg)
    for text, what in (("[1, 2", "is not valid YAML"), ("- a\n- b\n", "is not a mapping"), ("envs: [acrobot]\n", "lacks")):
        (tmp_path / "bad.yaml").write_text(text)
        with pytest.raises(VkdError, match=what):
            rb.load_config(tmp_path / "bad.yaml")
    # on the command line: exit code 2, the message, no traceback, nothing written
    done = subprocess.run([*VKD, "robustness", str(config(tmp_path, shots=[0]))], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "shots 0 is not a shot count" in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "rob").exists()


def test_a_noise_level_is_simulated_as_written_and_names_its_cell_exactly(tmp_path):
    cfg = rb.load_config(config(tmp_path, noise=[0.1234567, 0.001, 0.0010000001]))
    noisy = [s for s in rb.settings(cfg) if s.axis == "noise"]
    assert [(s.name, s.noise) for s in noisy] == [
        ("depol0.1234567", "depol=0.1234567,depol2=0.1234567"), ("depol0.001", "depol=0.001,depol2=0.001"),
        ("depol0.0010000001", "depol=0.0010000001,depol2=0.0010000001")]
    from vkd_policy.noise import NoiseModel

    assert NoiseModel.parse(noisy[0].noise).depolarizing_1q == 0.1234567


def test_a_folder_holding_other_or_damaged_results_is_refused_and_reported_by_name(tmp_path, capsys):
    """check_done reads every result under `out`: one evaluated with another seed (even outside this grid's
    cells), one of another kind, or one lacking a field the report reads is refused, naming the file; `vkd
    report` names a damaged cell too, and warns when a folder mixes kinds."""
    from vkd_train.cli.main import main

    cfg = rb.load_config(config(tmp_path))
    root = tmp_path / "rob"
    good = {"kind": "robustness", "env": "cartpole", "teacher_seed": 3, "head": "angle", "returns": [1.0], "mean": 1.0,
            "episodes": 2, "seed": 11, "wall_s": 1.0,
            "setting": {"name": "exact", "axis": "exact", "shots": 0, "noise": "", "device_model": "", "depol": 0.0}}
    cell = root / "cartpole/teacher3/angle/exact/result.json"
    cell.parent.mkdir(parents=True)
    cell.write_text(json.dumps(good))
    rb.check_done(rb.grid(cfg), cfg, root)  # outside this grid, same protocol: fine
    for bad, message in (({**good, "seed": 99}, "was evaluated otherwise: seed 99 (now 11)"),
                         ({**good, "kind": "finetune"}, "is not a robustness result"),
                         ({k: v for k, v in good.items() if k != "wall_s"}, "is not a complete robustness result"),
                         ({**good, "mean": "abc"}, "is not a complete robustness result")):
        cell.write_text(json.dumps(bad))
        with pytest.raises(VkdError, match=re.escape(message)):
            rb.check_done(rb.grid(cfg), cfg, root)
        if "complete" in message:  # the report reads those fields too
            assert main(["report", str(root), "--out", str(tmp_path / "rep")]) == 2
            assert message in capsys.readouterr().err
    cell.write_text("{not json")
    with pytest.raises(VkdError, match="is not a readable result"):
        rb.check_done(rb.grid(cfg), cfg, root)
    # a cell of this grid whose setting or student differs
    mine = root / "acrobot/teacher0/angle/exact/result.json"
    mine.parent.mkdir(parents=True)
    cell.unlink()
    mine.write_text(json.dumps({**good, "env": "acrobot", "teacher_seed": 0, "student_sha256": "0" * 64}))
    with pytest.raises(VkdError, match="student_sha256 '0000"):
        rb.check_done(rb.grid(cfg), cfg, root)
    # a folder that mixes a sweep's result with robustness cells: the report says what it leaves out
    mine.unlink()
    cell.write_text(json.dumps(good))
    sweep_result = root / "cartpole/teacher1/d8/budgetfull/rep0/result.json"  # a real one, from the budget study
    sweep_result.parent.mkdir(parents=True)
    sweep_result.write_text((ROOT / "docs/results/raw/cartpole/teacher1/d8/budgetfull/rep0/result.json").read_text())
    capsys.readouterr()
    main(["report", str(root), "--out", str(tmp_path / "mixed")])
    assert "1 vkd robustness results under" in capsys.readouterr().err


def test_the_grid_runs_the_cheap_axes_first_and_the_reference_once_per_teacher(tmp_path):
    cfg = rb.load_config(config(tmp_path, teacher_seeds=[0, 1], shots=[1, 64], noise=[1.0e-3, "1e-2"]))
    cells = rb.grid(cfg)
    names = [c.setting for c in cells]
    assert names == sorted(names, key=["exact", "shots1", "shots64", "depol0.001", "depol0.01", "device-FakeTorino"].index)
    assert len(set(names)) == 6
    assert [c.head for c in cells if c.head == "d8"] == ["d8", "d8"] and all(
        c.setting == "exact" for c in cells if c.head == "d8")
    assert len(cells) == 2 * (1 + 2 * 6)  # YAML's "1e-2" (a string) is taken as the number it spells
