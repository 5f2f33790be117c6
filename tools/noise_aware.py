#!/usr/bin/env python3
"""Noise-aware against noise-free VQC heads at one hardware read-out (issue 15, part 5), read top to bottom.

For every env x teacher x VQC head, start from the budget study's noise-free student (full budget, replica 0,
best checkpoint: the students ``vkd robustness`` evaluated) and fine-tune it twice with the same data, seed and
number of Adam steps:

* ``aware``: ``vkd distill --init STUDENT --shots 64 --noise depol=0.01,depol2=0.01``: the forward pass reads
  each <Z> out as 64 joint shots of the depolarised circuit, the gradient is the exact noisy one;
* ``control``: the same ``vkd distill --init STUDENT`` noise-free (so the extra training itself is controlled);

then evaluate both final heads at that read-out (``vkd evaluate --shots 64 --noise ...``) over EPISODES seeded
episodes. Fine-tuning rather than distilling from scratch: a full 20-epoch noise-aware distillation costs ~1.5-2.5 h
(Angle) to ~2-6 h (Amplitude) per head on this machine's two cores (this experiment's steps: 2.6-4.7 s and
4.1-11.2 s), 20 heads; FINE_TUNE below is what fits.

Resumable: every step writes its result atomically and is skipped when present and made with this file's
settings (a cell made otherwise is run again). ``--report`` writes the table to docs/results/noise_aware/: per
arm the mean over teachers with a 95 % t interval (n = 5 teachers: a percentile bootstrap over five covers
~85 %), the paired aware - control difference per teacher with its t interval, the paired t-test and the exact
sign-flip test (whose smallest two-sided p with five pairs is 2/32 = 0.0625). Usage::

    python tools/noise_aware.py --jobs 2 [--seed 0]      # run (or resume) every cell
    python tools/noise_aware.py --report                 # the table from what is done
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VKD = str(Path(sys.executable).parent / "vkd")

ENVS = ("cartpole", "acrobot")
TEACHERS = (0, 1, 2, 3, 4)
HEADS = ("angle", "amplitude")
STUDENT = "runs/budget/{env}/teacher{teacher}/{head}/budgetfull/rep0/best.pt"
BAG = "bags/{env}_seed{teacher}_kd"
SHOTS, NOISE = 64, "depol=0.01,depol2=0.01"
# the first 4000 recorded steps' whole episodes (3758-3994 steps: 15-16 batches of 256, the last smaller), twice
FINE_TUNE = ("--budget", "4000", "--epochs", "2", "--eval-every", "2", "--eval-episodes", "1")
EPISODES, EVAL_SEED = 20, 2_000_000  # not the distillation's selection seeds (1 000 000..)
OUT = ROOT / "runs" / "noise_aware"
RESULTS = ROOT / "docs" / "results" / "noise_aware"


def cells():
    """(env, teacher, head, arm) in a cheap-first order: the noise-free controls, then the Angle heads."""
    keys = [(e, t, h) for e in ENVS for t in TEACHERS for h in HEADS]
    out = [(*k, "control") for k in keys]
    out += [(*k, "aware") for k in keys if k[2] == "angle"] + [(*k, "aware") for k in keys if k[2] == "amplitude"]
    return out


def folder(env, teacher, head, arm) -> Path:
    return OUT / env / f"teacher{teacher}" / head / arm


def _json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def made_here(cell, seed: int) -> str | None:
    """Why the cell's result.json and eval.json are not this file's settings (None: they are)."""
    env, teacher, head, arm = cell
    out = folder(*cell)
    r, e = _json(out / "result.json"), _json(out / "eval.json")
    if r is None or e is None:
        return "not done"
    c = r.get("config", {})
    want = {"head": head, "seed": seed, "budget": int(FINE_TUNE[1]), "epochs": int(FINE_TUNE[3]),
            "init": str(ROOT / STUDENT.format(env=env, teacher=teacher, head=head)),
            "shots": SHOTS if arm == "aware" else 0, "noise": NOISE if arm == "aware" else ""}
    wrong = [k for k, v in want.items() if c.get(k) != v]
    if wrong:
        return f"result.json made with other {', '.join(wrong)}"
    if e.get("readout") != f"{SHOTS} shots, noise {NOISE}" or e.get("episodes") != EPISODES or e.get("seed") != EVAL_SEED:
        return "eval.json made with another read-out or episodes"
    return None


def run_cell(cell, seed: int) -> str:
    try:
        return _run_cell(cell, seed)
    except Exception as error:  # noqa: BLE001 - one cell's failure is reported, the others go on
        return f"{cell}: failed ({type(error).__name__}: {error})"


def _run_cell(cell, seed: int) -> str:
    env, teacher, head, arm = cell
    out = folder(*cell)
    why = made_here(cell, seed)
    if why is None:
        return f"{cell}: {_json(out / 'eval.json')['mean']:.1f} (done)"
    log = out.parent / f"{arm}.log"
    out.parent.mkdir(parents=True, exist_ok=True)
    student = ROOT / STUDENT.format(env=env, teacher=teacher, head=head)
    if not student.is_file():
        return f"{cell}: no student {student} (run `vkd sweep configs/paper_budget.yaml`)"
    readout = ("--shots", str(SHOTS), "--noise", NOISE)
    if _json(out / "result.json") is None or why.startswith("result.json"):
        (out / "eval.json").unlink(missing_ok=True)  # an evaluation of the head being replaced
        cmd = [VKD, "distill", "--bag", str(ROOT / BAG.format(env=env, teacher=teacher)), "--head", head,
               "--init", str(student), *FINE_TUNE, "--seed", str(seed), "--out", str(out), "--force"]
        cmd += list(readout) if arm == "aware" else []
        with open(log, "w") as handle:
            if subprocess.call(cmd, stdout=handle, stderr=subprocess.STDOUT, cwd=ROOT, timeout=4 * 3600) != 0:
                return f"{cell}: distill failed, see {log}"
    done = subprocess.run([VKD, "evaluate", "--policy", str(out / "final.pt"), "--env", env, "--episodes",
                           str(EPISODES), *readout, "--seed", str(EVAL_SEED), "--json"],
                          capture_output=True, text=True, cwd=ROOT, timeout=4 * 3600)
    if done.returncode != 0:
        return f"{cell}: evaluate failed: {done.stderr.strip()[-300:]}"
    mean = json.loads(done.stdout)["mean"]  # parsed before it is kept
    tmp = out / "eval.json.tmp"
    tmp.write_text(done.stdout)
    os.replace(tmp, out / "eval.json")
    return f"{cell}: {mean:.1f}"


def t_interval(values) -> tuple[float, float]:
    """95 % t interval of the mean of ``values`` (nan for fewer than two)."""
    import numpy as np
    from scipy import stats

    v = np.asarray(values, dtype=float)
    if len(v) < 2:
        return float("nan"), float("nan")
    half = stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v))
    return float(v.mean() - half), float(v.mean() + half)


def sign_flip_p(diffs) -> float:
    """Exact two-sided sign-flip (permutation) test of a zero mean difference over paired values."""
    import itertools

    import numpy as np

    d = np.asarray(diffs, dtype=float)
    observed = abs(d.sum())
    flips = [abs((d * np.array(s)).sum()) >= observed - 1e-12 for s in itertools.product((1, -1), repeat=len(d))]
    return float(np.mean(flips))


def report(seed: int = 0) -> None:
    import numpy as np
    from scipy import stats

    rows, raw, skipped = [], {}, []
    for env in ENVS:
        for head in HEADS:
            means = {"control": {}, "aware": {}}
            for arm in means:
                for t in TEACHERS:
                    why = made_here((env, t, head, arm), seed)
                    if why is not None:
                        skipped.append(f"{env}/teacher{t}/{head}/{arm}: {why}")
                        continue
                    r = _json(folder(env, t, head, arm) / "eval.json")
                    means[arm][t] = r["mean"]
                    raw[f"{env}/teacher{t}/{head}/{arm}"] = {"returns": r["returns"], "lengths": r["lengths"],
                                                              "mean": r["mean"], "readout": r["readout"]}
            both = sorted(set(means["control"]) & set(means["aware"]))
            if not both:
                continue
            control = [means["control"][t] for t in both]
            aware = [means["aware"][t] for t in both]
            diff = [a - c for a, c in zip(aware, control)]
            rows.append({"env": env, "head": head, "teachers": len(both),
                         "control": float(np.mean(control)), "control_ci": t_interval(control),
                         "aware": float(np.mean(aware)), "aware_ci": t_interval(aware),
                         "diff": float(np.mean(diff)), "diff_ci": t_interval(diff),
                         "p_t": float(stats.ttest_rel(aware, control).pvalue) if len(both) > 1 else float("nan"),
                         "p_sign": sign_flip_p(diff), "wins": sum(d > 0 for d in diff),
                         "per_teacher": {t: (c, a) for t, c, a in zip(both, control, aware)}})
    RESULTS.mkdir(parents=True, exist_ok=True)

    def ci(pair):
        lo, hi = pair
        return "—" if lo != lo else f"[{lo:.1f}, {hi:.1f}]"

    lines = ["| env | head | n | noise-free (control) | 95 % CI | noise-aware | 95 % CI | aware − control | 95 % CI "
             "| aware better | p (paired t) | p (sign flip) |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['env']} | {r['head']} | {r['teachers']} | {r['control']:.1f} | {ci(r['control_ci'])} | "
                     f"{r['aware']:.1f} | {ci(r['aware_ci'])} | {r['diff']:+.1f} | {ci(r['diff_ci'])} | "
                     f"{r['wins']}/{r['teachers']} | {r['p_t']:.3f} | {r['p_sign']:.4f} |")
    per = ["| env | head | teacher | control | aware |", "|---|---|---|---|---|"]
    for r in rows:
        for t, (c, a) in r["per_teacher"].items():
            per.append(f"| {r['env']} | {r['head']} | {t} | {c:.1f} | {a:.1f} |")
    text = (f"Returns at {SHOTS} shots and depolarising 1e-2 ({NOISE}), {EPISODES} episodes per head (seeds "
            f"{EVAL_SEED}..), mean over teachers; intervals: 95 % t over teachers; n teachers per row, four rows "
            "(no correction for multiplicity).\n\n" + "\n".join(lines) + "\n\nPer teacher (mean return over the "
            "episodes):\n\n" + "\n".join(per) + "\n")
    if skipped:
        text += "\nNot in the table (not done, or made with other settings):\n\n" + "\n".join(f"- {k}" for k in skipped) + "\n"
    (RESULTS / "table.md").write_text(text)
    (RESULTS / "raw.json").write_text(json.dumps(raw, indent=1, sort_keys=True) + "\n")
    print(text)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--jobs", type=int, default=1, help="cells run side by side (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="fine-tuning seed (batch order, shot generator; default 0)")
    parser.add_argument("--report", action="store_true", help="only write the table from the finished cells")
    args = parser.parse_args()
    if args.report:
        report(args.seed)
        return 0
    todo = cells()
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        for k, line in enumerate(pool.map(lambda c: run_cell(c, args.seed), todo), 1):
            print(f"[{k}/{len(todo)}] {line}", flush=True)
    report(args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
