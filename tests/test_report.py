"""``vkd report``: committed tables regenerate from their committed ``raw/``; missing inputs are named;
the budget study's CI, smallest solved budget and the three claims decide as documented."""
from __future__ import annotations

import csv
import io
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vkd_train.learn import report as rp

ROOT = Path(__file__).resolve().parents[1]
VKD = [sys.executable, "-m", "vkd_train.cli"]
#: every committed results folder with its raw results: (folder, the files regenerated from raw/)
TABLES = ("table2.md", "table3.md", "table2.csv", "table3.csv")
COMMITTED = [(ROOT / "docs/results", TABLES + ("budget.md", "budget.csv")),
             (ROOT / "docs/results/budget", TABLES + ("budget.md", "budget.csv")),
             (ROOT / "docs/results/budget/ablation_amplitude", TABLES),
             (ROOT / "docs/results/finetune", ("finetune.md", "finetune.csv")),
             (ROOT / "docs/results/lunar", TABLES),
             (ROOT / "docs/results/lunar/budget", TABLES + ("budget.md", "budget.csv"))]


@pytest.mark.parametrize("folder,files", COMMITTED, ids=[str(f.relative_to(ROOT)) for f, _ in COMMITTED])
def test_the_committed_tables_regenerate_from_the_committed_raw_results(folder, files, tmp_path):
    assert (folder / "raw").is_dir(), f"{folder / 'raw'} is not committed"
    if rp.collect(folder / "raw"):
        rp.report(folder / "raw", tmp_path)
    else:
        rp.finetune_report(folder / "raw", tmp_path)
    for name in files:
        assert (folder / name).is_file(), f"{folder / name} is not committed"
        assert (tmp_path / name).read_text() == (folder / name).read_text(), \
            f"{name} differs from what `vkd report {folder / 'raw'}` gives"


def _copy_raw(tmp: Path, keep) -> Path:
    out = tmp / "raw"
    for f in (ROOT / "docs/results/raw").rglob("result.json"):
        if keep(f):
            dst = out / f.relative_to(ROOT / "docs/results/raw")
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(f, dst)
    return out


def test_a_report_without_full_budget_runs_says_so_and_writes_no_empty_table(tmp_path):
    raw = _copy_raw(tmp_path, lambda f: "budget16000" in f.parts)
    done = subprocess.run([*VKD, "report", str(raw), "--out", str(tmp_path / "out")], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert "missing: Tables 2 and 3 need full-budget runs" in done.stdout
    assert not (tmp_path / "out/table2.csv").exists() and not (tmp_path / "out/table2.md").exists()
    page = (tmp_path / "out/report.md").read_text()
    assert "**Missing**" in page and "## Main comparison" not in page and "budgets 16k;" in page
    assert all(p.stat().st_size > 0 for p in (tmp_path / "out").iterdir())


def test_a_single_env_report_draws_one_panel(tmp_path):
    from PIL import Image

    both = rp.report(ROOT / "docs/results/raw", tmp_path / "both")
    raw = _copy_raw(tmp_path, lambda f: "acrobot" in f.parts)
    one = rp.report(raw, tmp_path / "one")
    assert {r["env"] for r in one["table2"]} == {"acrobot"} and len(both["table2"]) == 2 * len(one["table2"])
    for fig in ("budget.png", "tradeoff.png"):
        w_one, w_both = Image.open(tmp_path / "one" / fig).size[0], Image.open(tmp_path / "both" / fig).size[0]
        assert w_both > 1.8 * w_one, (fig, w_one, w_both)
    assert "CartPole" not in (tmp_path / "one/budget.md").read_text()


def _rows(values: dict) -> list[dict]:
    """Synthetic result rows: ``{(head, budget): [[replicas of teacher 0], [of teacher 1], ...]}``."""
    rows = []
    for (head, budget), teachers in values.items():
        for t, reps in enumerate(teachers):
            for r, v in enumerate(reps):
                rows.append({"env": "cartpole", "head": head, "budget": None if budget == "full" else budget,
                             "teacher_seed": t, "replica": r, "selected": float(v),
                             "dataset": {"steps": 24_000 if budget == "full" else budget}})
    return rows


def _grid(d8, angle, amplitude) -> list[dict]:
    """Per head a function (budget, teacher, replica) -> return over 1k, 4k, full; 5 teachers x 3 replicas."""
    values = {}
    for head, f in (("d8", d8), ("angle", angle), ("amplitude", amplitude)):
        for b in (1000, 4000, "full"):
            values[(head, b)] = [[f(b, t, r) for r in range(3)] for t in range(5)]
    return _rows(values)


def _verdicts(rows) -> dict:
    return {c["claim"].split()[0] + " " + c["claim"].split()[1]: c["verdict"] for c in rp.claims(rows, rp.budget_table(rows))}


def steady(b, t, r):
    return 490 + (t + r) % 3


def test_the_budget_claims_decide_as_documented():
    hungry = _grid(steady, steady, lambda b, t, r: {1000: 300, 4000: 470}.get(b, 488) + (t + r) % 3)
    v = _verdicts(hungry)
    assert v["Amplitude VQC"] == "holds" and v["Classical D8"] == "holds" and v["Angle VQC"] == "does not hold"
    solved = rp.smallest_solved(rp.budget_table(hungry))
    assert solved[("cartpole", "amplitude")] == "full" and solved[("cartpole", "d8")] == 1000
    # a constant offset to D8 at every budget (above the threshold) is viable, not data-hungry
    offset = _grid(steady, steady, lambda b, t, r: 480 + (t * r) % 4)
    assert _verdicts(offset)["Amplitude VQC"] == "partly"
    # angle spread wide at the low budgets only
    wide = _grid(steady, lambda b, t, r: 490 + (0 if b == "full" else (-1) ** (t + r) * 8 * (t + 1)), steady)
    assert _verdicts(wide)["Angle VQC"] == "holds"
    # an amplitude head that is poor at every budget is neither viable nor data-hungry
    poor = _grid(steady, steady, lambda b, t, r: 300 + (t + r) % 3)
    assert _verdicts(poor)["Amplitude VQC"] == "does not hold"
    # D8 falls at 1k: not insensitive
    falls = _grid(lambda b, t, r: 400 + t if b == 1000 else steady(b, t, r), steady, steady)
    assert _verdicts(falls)["Classical D8"] == "does not hold"


def test_the_cluster_bootstrap_resamples_teachers_not_replicas():
    tight = {t: [100.0 + t] * 3 for t in range(5)}
    lo, hi = rp.cluster_ci(tight)
    assert 100 < lo < 102 < hi < 104
    # replicas of one teacher that agree do not narrow the CI: 3 copies give the teachers' CI
    lo1, hi1 = rp.cluster_ci({t: [100.0 + t] for t in range(5)})
    assert (lo, hi) == (lo1, hi1)
    assert np.isnan(rp.cluster_ci({0: [1.0, 2.0, 3.0]})[0])


def test_feature_statistics_on_known_features():
    from vkd_train.learn.features import statistics

    n = 200
    phi = np.zeros((n, 512))
    actions = np.arange(n) % 2
    phi[:, 0] = 1.0 + actions  # action 1: twice the norm, same direction ...
    phi[actions == 1, 1] = 2.0  # ... and a second component
    phi[:, 5] = 0.5
    s = statistics(phi, actions)
    assert s["dead"] == pytest.approx(509 / 512) and s["zero"] == pytest.approx(1 - (3 * n / 2 + 2 * n / 2) / (512 * n))
    assert s["top8"] == pytest.approx(1.0) and s["probe_direction"] == 1.0 and s["probe_features"] == 1.0
    norms = np.where(actions == 1, np.sqrt(4 + 4 + 0.25), np.sqrt(1 + 0.25))
    assert s["norm_cv"] == pytest.approx(norms.std() / norms.mean())
    pr = np.where(actions == 1, (8.25 ** 2) / (16 + 16 + 0.0625), (1.25 ** 2) / (1 + 0.0625))
    assert s["participation"] == pytest.approx(pr.mean())
    # the direction alone cannot tell two actions whose features differ only in norm
    only_norm = np.zeros((n, 512))
    only_norm[:, 3] = 1.0 + actions
    assert statistics(only_norm, actions)["probe_direction"] == 0.5


def test_untested_claims_say_why_and_bad_results_are_named(tmp_path):
    two = [r for r in _grid(steady, steady, steady) if r["teacher_seed"] < 2]
    assert {c["verdict"] for c in rp.claims(two, rp.budget_table(two))} == {"untested"}
    # equal non-zero differences at every pair are a widening (p = 0), not "no evidence"
    hungry = _grid(steady, steady, lambda b, t, r: 470 if b == 1000 else 490)
    assert _verdicts(hungry)["Amplitude VQC"] == "holds"
    bad = tmp_path / "runs/x/result.json"
    bad.parent.mkdir(parents=True)
    bad.write_text('{"env": "cartpole"')
    with pytest.raises(rp.VkdError, match="not a readable result"):
        rp.report(tmp_path / "runs", tmp_path / "out")
    bad.write_text('{"env": "cartpole", "head": "d8"}')
    with pytest.raises(rp.VkdError, match="is not a vkd result"):
        rp.report(tmp_path / "runs", tmp_path / "out")


def test_a_report_of_a_task_without_a_builtin_threshold_renders(tmp_path):
    rows = _copy_raw(tmp_path, lambda f: "acrobot" in f.parts and "budget16000" not in f.parts)
    for f in rows.rglob("result.json"):
        r = json.loads(f.read_text())
        r["env"] = "toyenv:ToyReach-v0"
        f.write_text(json.dumps(r))
    out = rp.report(rows, tmp_path / "out")
    assert out["table2"] and all(r["env"] == "toyenv:ToyReach-v0" for r in out["table2"])
    assert "toyenv:ToyReach-v0" in (tmp_path / "out/table2.md").read_text()


def test_seed_sets_the_bootstrap_of_every_ci_and_only_it(tmp_path):
    """`vkd report --seed N`: the same seed gives the same bytes; another seed other CI bounds (the bootstrap's
    resampling) and the same means; the default is the committed reports' seed 0."""
    raw = ROOT / "docs/results/budget/raw"
    outs = {}
    for name, extra in (("default", ()), ("zero", ("--seed", "0")), ("seven", ("--seed", "7")), ("again", ("--seed", "7"))):
        done = subprocess.run([*VKD, "report", str(raw), "--out", str(tmp_path / name), *extra], capture_output=True,
                              text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        outs[name] = {f: (tmp_path / name / f).read_text() for f in ("table2.csv", "budget.csv")}
    assert outs["default"] == outs["zero"] and outs["seven"] == outs["again"]
    assert "Bootstrap seed of every CI: 7" in (tmp_path / "seven/report.md").read_text()
    assert "seed of every CI" not in (tmp_path / "zero/report.md").read_text()
    for f in ("table2.csv", "budget.csv"):
        assert outs["zero"][f] == (raw.parent / f).read_text()  # the committed tables are seed 0's
        zero, seven = (list(csv.DictReader(io.StringIO(outs[k][f]))) for k in ("zero", "seven"))
        assert [r["ci_low"] for r in zero] != [r["ci_low"] for r in seven], f
        mean = "selected_mean" if f == "table2.csv" else "mean"
        assert [r[mean] for r in zero] == [r[mean] for r in seven], f
    # the fine-tuning and robustness reports draw their CIs with it too
    for kind, folder, table, low, mean in (("finetune", ROOT / "docs/results/finetune", "finetune.csv", "final_ci_low",
                                            "final_mean"),
                                           ("robustness", ROOT / "docs/results/robustness", "robustness.csv", "ci_low",
                                            "mean")):
        got = {}
        for seed in ("0", "7"):
            done = subprocess.run([*VKD, "report", str(folder / "raw"), "--out", str(tmp_path / f"{kind}{seed}"),
                                   "--seed", seed], capture_output=True, text=True, timeout=300)
            assert done.returncode == 0, done.stderr
            got[seed] = list(csv.DictReader(io.StringIO((tmp_path / f"{kind}{seed}" / table).read_text())))
        assert (tmp_path / f"{kind}0" / table).read_text() == (folder / table).read_text(), kind
        assert [r[low] for r in got["0"]] != [r[low] for r in got["7"]], kind
        assert [r[mean] for r in got["0"]] == [r[mean] for r in got["7"]], kind
        assert "seed of every CI: 7" in (tmp_path / f"{kind}7/report.md").read_text(), kind
    bad = subprocess.run([*VKD, "report", str(raw), "--out", str(tmp_path / "bad"), "--seed", "-1"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--seed" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "bad").exists()
