"""The vkd command: help lists every subcommand; unfinished ones say so and fail."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

VKD = str(Path(sys.executable).parent / "vkd")


def test_help_lists_the_subcommands():
    out = subprocess.run([VKD, "--help"], capture_output=True, text=True, check=True).stdout
    for cmd in ("teacher", "evaluate", "record", "bag", "agreement", "distill", "sweep", "report", "bench", "demo"):
        assert f"    {cmd}" in out, cmd


def test_the_committed_sample_bag_reads_and_names_its_teacher():
    import json

    out = subprocess.run([VKD, "bag", "info", str(Path(__file__).parents[1] / "bags/samples/acrobot_seed0_3ep"), "--json"],
                         capture_output=True, text=True, check=True).stdout
    info = json.loads(out)
    assert info["episodes"] == 3 and info["env_id"] == "vkd/AcrobotPixels-v0"
    assert info["teacher"].endswith("models/teachers/acrobot_seed0.pt")
    import hashlib  # recorded by the shipped teacher itself (a retrained teacher needs a re-recorded sample)

    shipped = Path(__file__).parents[1] / "models/teachers/acrobot_seed0.pt"
    assert info["teacher_sha256"] == hashlib.sha256(shipped.read_bytes()).hexdigest()


def test_user_mistakes_give_usage_errors_not_tracebacks():
    done = subprocess.run([VKD, "evaluate", "--env", "pong"], capture_output=True, text=True)
    assert done.returncode == 2 and "required: --policy" in done.stderr and "Traceback" not in done.stderr
    teacher = str(Path(__file__).parents[1] / "models/teachers/cartpole_seed0.pt")
    done = subprocess.run([VKD, "evaluate", "--policy", teacher, "--env", "pong"], capture_output=True, text=True)
    assert done.returncode == 2 and "unknown env 'pong'" in done.stderr and "Traceback" not in done.stderr
    done = subprocess.run([VKD, "video", "--policy", teacher, "--env", "pong", "--out", "x.mp4"], capture_output=True, text=True)
    assert done.returncode == 2 and "unknown env 'pong'" in done.stderr and "Traceback" not in done.stderr


def test_bench_render_prints_side_by_side_rates_and_ratios_as_json():
    import json

    done = subprocess.run([VKD, "bench", "render", "--frames", "60", "--json"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = json.loads(done.stdout)
    assert [r["env"] for r in rows] == ["cartpole", "acrobot"]
    for r in rows:
        assert r["reference_fps"] > 0 and r["fast_fps"] > 0
        assert abs(r["ratio"] - r["fast_fps"] / r["reference_fps"]) < 1e-9


def test_bench_heads_times_every_head_and_backend_side_by_side_as_json():
    import json

    done = subprocess.run([VKD, "bench", "heads", "--quick", "--json"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    rows = {(r["head"], r["backend"]): r for r in result["rows"]}
    assert set(rows) == {("d512", "torch"), ("d16", "torch"), ("d8", "torch")} | {
        (h, b) for h in ("angle", "amplitude") for b in ("fused", "default.qubit", "lightning.qubit")}
    for r in rows.values():
        assert r["train_step_s"] > 0 and r["infer_batch1_ms"] > 0
    for key in [("d512", "torch"), ("d16", "torch"), ("d8", "torch"), ("angle", "fused"), ("amplitude", "fused")]:
        t = rows[key]["threads"]  # each fast head in its fastest use of the same cores
        assert 1 <= t["torch"] <= result["cores"] and 1 <= t["kernel"] <= result["cores"]
    q = result["ratios"]
    for h in ("angle", "amplitude"):  # the printed ratios are the rows' own timings
        fused = rows[(h, "fused")]
        assert abs(q[f"{h}_fused_vs_lightning"] - rows[(h, "lightning.qubit")]["train_per_sample_s"]
                   / fused["train_per_sample_s"]) < 1e-9 * q[f"{h}_fused_vs_lightning"]
        assert abs(q[f"{h}_fused_step_over_d8_step"] - fused["train_step_256_s"]
                   / rows[("d8", "torch")]["train_step_256_s"]) < 1e-9
