"""``vkd report RESULTS_DIR --out DIR``: the paper's tables and figures from sweep results.

Reads every ``result.json`` under RESULTS_DIR and writes to DIR:

* ``table2.md`` / ``table2.csv``: selected and final return (mean +- SD over teacher seeds and
  replicas), drift, a bootstrap 95 % confidence interval of the mean selected return, and a
  paired test of each head against Classical D8 (same teachers: paired t-test on selected return);
* ``table3.md`` / ``table3.csv``: head parameters, reduction vs D512 (%), training minutes (median),
  share of training time in the circuit simulation (%);
* ``budget.png``: selected return against KD budget per head, the solved thresholds (475, -100)
  drawn dashed; ``tradeoff.png``: selected return against parameter reduction;
* ``report.md``: all of it on one page.

Full-budget rows are the runs whose budget is ``full``; the budget figure uses every budget.
"""
from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from vkd_env.errors import VkdError

HEAD_ORDER = ["d512", "d16", "d8", "angle", "amplitude"]
LABELS = {"d512": "Classical (D512)", "d16": "Classical (D16)", "d8": "Classical (D8)",
          "angle": "Angle VQC (8Q)", "amplitude": "Amplitude VQC (9Q)"}
ENV_LABELS = {"cartpole": "CartPole Pixels", "acrobot": "Acrobot Pixels"}
THRESHOLDS = {"cartpole": 475.0, "acrobot": -100.0}


def collect(root: Path) -> list[dict]:
    rows = []
    for f in sorted(root.rglob("result.json")):
        r = json.loads(f.read_text())
        budget = r["config"].get("budget")
        teacher_seed = None
        for part in f.parts:
            if part.startswith("teacher") and part[7:].isdigit():
                teacher_seed = int(part[7:])
        rows.append({**r, "budget": budget, "teacher_seed": teacher_seed, "replica": r["config"]["seed"], "file": str(f)})
    return rows


def bootstrap_ci(values, n: int = 10_000, seed: int = 0) -> tuple[float, float]:
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = values[rng.integers(len(values), size=(n, len(values)))].mean(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def paired_test(a: dict, b: dict) -> float:
    """p-value of a paired t-test on matching keys (teacher seed, replica); nan if < 2 pairs."""
    from scipy import stats

    keys = sorted(set(a) & set(b))
    if len(keys) < 2:
        return float("nan")
    x, y = np.array([a[k] for k in keys]), np.array([b[k] for k in keys])
    if np.allclose(x - y, 0):
        return 1.0
    return float(stats.ttest_rel(x, y).pvalue)


def fmt(mean: float, sd: float, digits: int = 1) -> str:
    return f"{mean:.{digits}f} ± {sd:.{digits}f}"


def tables(rows: list[dict]) -> tuple[list[dict], list[dict]]:
    full = [r for r in rows if r["budget"] is None]
    by = defaultdict(list)
    for r in full:
        by[(r["env"], r["head"])].append(r)
    t2, t3 = [], []
    for env in ("cartpole", "acrobot"):
        d8 = {(r["teacher_seed"], r["replica"]): r["selected"] for r in by.get((env, "d8"), [])}
        for head in HEAD_ORDER:
            rs = by.get((env, head))
            if not rs:
                continue
            sel = np.array([r["selected"] for r in rs])
            fin = np.array([r["final"] for r in rs])
            lo, hi = bootstrap_ci(sel)
            mine = {(r["teacher_seed"], r["replica"]): r["selected"] for r in rs}
            p = paired_test(mine, d8) if head != "d8" else float("nan")
            t2.append({"env": env, "head": head, "n": len(rs), "selected_mean": sel.mean(), "selected_sd": sel.std(ddof=1) if len(rs) > 1 else 0.0,
                       "final_mean": fin.mean(), "final_sd": fin.std(ddof=1) if len(rs) > 1 else 0.0,
                       "drift": float((sel - fin).mean()), "ci_low": lo, "ci_high": hi, "p_vs_d8": p,
                       "solved_share": float((sel >= THRESHOLDS[env]).mean())})
            minutes = np.array([r["train_seconds"] for r in rs]) / 60
            t3.append({"env": env, "head": head, "params": rs[0]["head_parameters"],
                       "reduction": rs[0]["reduction_vs_d512"], "train_min_median": float(np.median(minutes)),
                       "quantum_pct": 100 * float(np.median([r["quantum_fraction"] for r in rs])) if head in ("angle", "amplitude") else None})
    return t2, t3


def _write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        path.write_text("")
        return
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def markdown_t2(t2: list[dict]) -> str:
    lines = ["| Environment | Variant | n | Selected return | Final return | Drift | 95% CI (selected) | p vs D8 |",
             "|---|---|---|---|---|---|---|---|"]
    for r in t2:
        p = "—" if np.isnan(r["p_vs_d8"]) else f"{r['p_vs_d8']:.3f}"
        ci = "—" if np.isnan(r["ci_low"]) else f"[{r['ci_low']:.1f}, {r['ci_high']:.1f}]"
        lines.append(f"| {ENV_LABELS[r['env']]} | {LABELS[r['head']]} | {r['n']} | {fmt(r['selected_mean'], r['selected_sd'])} | "
                     f"{fmt(r['final_mean'], r['final_sd'])} | {r['drift']:.1f} | {ci} | {p} |")
    return "\n".join(lines)


def markdown_t3(t3: list[dict]) -> str:
    lines = ["| Environment | Variant | Head params | Red. (%) | Train (min, median) | Circuit sim. (%) |",
             "|---|---|---|---|---|---|"]
    for r in t3:
        red = "—" if r["head"] == "d512" else f"{r['reduction']:.1f}"
        q = "—" if r["quantum_pct"] is None else f"{r['quantum_pct']:.1f}"
        lines.append(f"| {ENV_LABELS[r['env']]} | {LABELS[r['head']]} | {r['params']} | {red} | {r['train_min_median']:.2f} | {q} |")
    return "\n".join(lines)


def figures(rows: list[dict], t2: list[dict], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    budget_heads = {r["head"] for r in rows if r["budget"] is not None}
    # the budget curves: every reduced budget, and the full-budget runs at their dataset size
    budgets = [r if r["budget"] is not None else {**r, "budget": r["dataset"]["steps"]}
               for r in rows if r["head"] in budget_heads]
    if budgets:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        for ax, env in zip(axes, ("cartpole", "acrobot")):
            for head in HEAD_ORDER:
                pts = defaultdict(list)
                for r in budgets:
                    if r["env"] == env and r["head"] == head:
                        pts[round(r["budget"], -3)].append(r["selected"])
                if pts:
                    xs = sorted(pts)
                    ax.errorbar([x / 1000 for x in xs], [np.mean(pts[x]) for x in xs], yerr=[np.std(pts[x]) for x in xs],
                                marker="o", capsize=3, label=LABELS[head])
            ax.axhline(THRESHOLDS[env], ls="--", color="grey", lw=1, label=f"solved ({THRESHOLDS[env]:g})")
            ax.set_title(ENV_LABELS[env])
            ax.set_xlabel("KD budget (thousand steps)")
            ax.set_ylabel("selected return")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "budget.png", dpi=120)
        plt.close(fig)
        made.append("budget.png")
    if t2:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        red = {(r["env"], r["head"]): r["reduction_vs_d512"] for r in rows}
        for ax, env in zip(axes, ("cartpole", "acrobot")):
            for r in [x for x in t2 if x["env"] == env]:
                ax.errorbar(red[(env, r["head"])], r["selected_mean"], yerr=r["selected_sd"], marker="o", capsize=3,
                            label=LABELS[r["head"]])
            ax.axhline(THRESHOLDS[env], ls="--", color="grey", lw=1)
            ax.set_title(ENV_LABELS[env])
            ax.set_xlabel("trainable head parameter reduction vs D512 (%)")
            ax.set_ylabel("selected return")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "tradeoff.png", dpi=120)
        plt.close(fig)
        made.append("tradeoff.png")
    return made


def report(root: str | Path, out: str | Path) -> dict:
    root, out = Path(root), Path(out)
    if not root.is_dir():
        raise VkdError(f"{root} is not a directory", "pass the `out` folder of a sweep (e.g. runs/paper_main)")
    rows = collect(root)
    if not rows:
        raise VkdError(f"no result.json under {root}", "run `vkd sweep CONFIG` (or `vkd distill`) first")
    out.mkdir(parents=True, exist_ok=True)
    t2, t3 = tables(rows)
    _write_csv(out / "table2.csv", t2)
    _write_csv(out / "table3.csv", t3)
    (out / "table2.md").write_text(markdown_t2(t2) + "\n")
    (out / "table3.md").write_text(markdown_t3(t3) + "\n")
    pics = figures(rows, t2, out)
    page = ["# vkd results", "", f"From {len(rows)} runs under `{root}`.", "", "## Main comparison (full budget)", "",
            markdown_t2(t2), "", "Mean ± SD over teacher seeds × replicas; 95 % CI: bootstrap of the mean (10 000 resamples); "
            "p: paired t-test of selected return against Classical (D8) with the same teachers.", "",
            "## Computational trade-offs", "", markdown_t3(t3), ""]
    page += [f"![{p}]({p})" for p in pics]
    (out / "report.md").write_text("\n".join(page) + "\n")
    return {"runs": len(rows), "table2": t2, "table3": t3, "figures": pics}


def run(args: argparse.Namespace) -> int:
    r = report(args.results_dir, args.out)
    print(markdown_t2(r["table2"]))
    print()
    print(markdown_t3(r["table3"]))
    print(f"\nwrote {args.out}/report.md, table2/3 (.md, .csv) and {', '.join(r['figures']) or 'no figures'} "
          f"from {r['runs']} runs")
    return 0
