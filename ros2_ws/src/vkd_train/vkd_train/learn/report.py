"""``vkd report RESULTS_DIR --out DIR``: the paper's tables and figures from sweep results.

Reads every ``result.json`` under RESULTS_DIR and writes to DIR:

* ``table2.md`` / ``table2.csv``: selected and final return (mean +- SD over teacher seeds and
  replicas), drift, a bootstrap 95 % confidence interval of the mean selected return, and a
  paired test of each head against Classical D8 (same teachers: paired t-test on selected return);
* ``table3.md`` / ``table3.csv``: head parameters, reduction vs D512 (%), training minutes (median),
  share of training time in the circuit simulation (%);
* ``budget.md`` / ``budget.csv`` (when the runs hold reduced budgets): per env, head and budget the
  mean return with a 95 % confidence interval over teachers x replicas (a cluster bootstrap: teachers
  are resampled with all their replicas, since replicas of one teacher are not independent), the
  smallest budget whose CI lies above the solved threshold, and the paper's three budget claims
  tested one by one (:func:`claims`);
* ``budget.png``: return against KD budget per head on a log axis, the CI as a band, the solved
  thresholds (475, -100) dashed; ``tradeoff.png``: selected return against parameter reduction;
* ``report.md``: all of it on one page, and what is missing when the runs fill no table.

Full-budget rows are the runs whose budget is ``full``; the budget study uses every budget, the
full-budget runs at their dataset size. Only the envs present get a panel.
"""
from __future__ import annotations

import argparse
import csv
import functools
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from vkd_env.envs import BUILTINS, label as env_label
from vkd_env.errors import VkdError

HEAD_ORDER = ["d512", "d16", "d8", "angle", "amplitude"]
LABELS = {"d512": "Classical (D512)", "d16": "Classical (D16)", "d8": "Classical (D8)",
          "angle": "Angle VQC (8Q)", "amplitude": "Amplitude VQC (9Q)"}
#: claims(): a full-budget mean this share of |threshold| below the threshold still counts as viable
VIABLE = 0.2
#: cluster_ci(): fewer teachers than this give no CI (and no 'above threshold')
MIN_TEACHERS = 3


def collect(root: Path) -> list[dict]:
    rows = []
    for f in sorted(root.rglob("result.json")):
        r = _read_result(f)
        if is_finetune_result(r) or r.get("kind") == "robustness":  # finetune_report's, robustness.report's
            continue
        budget = r["config"].get("budget")
        teacher_seed = None
        for part in f.parts:
            if part.startswith("teacher") and part[7:].isdigit():
                teacher_seed = int(part[7:])
        rows.append({**r, "budget": budget, "teacher_seed": teacher_seed, "replica": r["config"]["seed"], "file": str(f)})
    return rows


def _read_result(f: Path) -> dict:
    """One result.json, or a VkdError naming the file (truncated, not JSON, not a vkd result)."""
    try:
        r = json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise VkdError(f"{f} is not a readable result ({type(error).__name__}: {error})",
                       "remove it (its run is redone by rerunning the sweep) or repair it") from None
    if isinstance(r, dict) and r.get("kind") == "robustness":  # checked by vkd_train.learn.robustness.collect
        return r
    need = ("curve", "steps_to_threshold", "env", "head", "config") if isinstance(r, dict) and "curve" in r else \
        ("env", "head", "selected", "final", "config", "dataset")
    if not isinstance(r, dict) or any(k not in r for k in need) or not isinstance(r["config"], dict):
        raise VkdError(f"{f} is not a vkd result (it lacks {', '.join(k for k in need if not isinstance(r, dict) or k not in r)})",
                       "keep only vkd's result.json files under the results folder")
    return r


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


@functools.lru_cache(maxsize=None)
def threshold_of(env: str) -> float | None:
    """The solved threshold of an env, :func:`vkd_env.envs.spec`'s: the builtins' (475, -100), else its
    gymnasium ``reward_threshold`` (None when it has none or cannot be made here: no threshold line, no
    'above threshold'). Cached: a gymnasium id is made once per report, not once per row."""
    try:
        from vkd_env.envs import spec

        return spec(env).reward_threshold
    except Exception:  # noqa: BLE001 - a report of results from elsewhere still renders
        return None


def _above(value: float, env: str) -> bool:
    thr = threshold_of(env)
    return thr is not None and not np.isnan(value) and value >= thr


def _solved_share(values: np.ndarray, env: str) -> float:
    """The share of runs at or above the env's threshold (nan without one)."""
    thr = threshold_of(env)
    return float((values >= thr).mean()) if thr is not None else float("nan")


def _envs(rows: list[dict]) -> list[str]:
    """The envs present, in the paper's order first."""
    found = {r["env"] for r in rows}
    return [e for e in BUILTINS if e in found] + sorted(found - set(BUILTINS))


def cluster_ci(groups: dict, n: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95 % bootstrap CI of the mean over ``{teacher: [values of its replicas]}``: teachers are
    resampled with replacement, each bringing all its replicas; nan with fewer than ``MIN_TEACHERS``."""
    keys = sorted(groups, key=str)
    if len(keys) < MIN_TEACHERS:  # two teachers' "CI" would be the range of their two means
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    sums = np.array([np.sum(groups[k]) for k in keys])
    counts = np.array([len(groups[k]) for k in keys])
    pick = rng.integers(len(keys), size=(n, len(keys)))
    means = sums[pick].sum(1) / counts[pick].sum(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def _budget_of(r: dict):
    return "full" if r["budget"] is None else int(r["budget"])


def budget_table(rows: list[dict], seed: int = 0) -> list[dict]:
    """One row per (env, head, budget) of every head that has a reduced-budget run (``seed``: the CIs' resampling)."""
    heads = {(r["env"], r["head"]) for r in rows if r["budget"] is not None}
    out = []
    for env in _envs(rows):
        for head in HEAD_ORDER:
            if (env, head) not in heads:
                continue
            mine = [r for r in rows if r["env"] == env and r["head"] == head]
            for b in sorted({_budget_of(r) for r in mine}, key=lambda b: float("inf") if b == "full" else b):
                rs = [r for r in mine if _budget_of(r) == b]
                vals = np.array([r["selected"] for r in rs])
                groups = defaultdict(list)
                for r in rs:
                    groups[r["teacher_seed"]].append(r["selected"])
                lo, hi = cluster_ci(groups, seed=seed)
                out.append({"env": env, "head": head, "budget": b,
                            "steps": float(np.mean([r["dataset"]["steps"] for r in rs])), "n": len(rs),
                            "teachers": len(groups), "mean": float(vals.mean()),
                            "sd": float(vals.std(ddof=1)) if len(rs) > 1 else 0.0, "ci_low": lo, "ci_high": hi,
                            "above_threshold": _above(lo, env),
                            "solved_share": _solved_share(vals, env)})
    return out


def smallest_solved(bt: list[dict]) -> dict:
    """``{(env, head): budget}``: the smallest budget whose CI lies above the threshold (None: none)."""
    out = {}
    for r in bt:
        key = (r["env"], r["head"])
        out.setdefault(key, None)
        if r["above_threshold"] and out[key] is None:
            out[key] = r["budget"]
    return out


def _widening(rows: list[dict], env: str, budget) -> tuple[float, float, int]:
    """Mean of (amplitude - D8 at ``budget``) - (amplitude - D8 at full) over matching (teacher,
    replica), and its one-sample t-test p; nan with fewer than 2 pairs."""
    from scipy import stats

    def by(head, b):
        return {(r["teacher_seed"], r["replica"]): r["selected"] for r in rows
                if r["env"] == env and r["head"] == head and _budget_of(r) == b}

    a, d, af, df = by("amplitude", budget), by("d8", budget), by("amplitude", "full"), by("d8", "full")
    keys = sorted(set(a) & set(d) & set(af) & set(df), key=str)
    per_teacher = defaultdict(list)  # replicas of one teacher are not independent: one number per teacher
    for k in keys:
        per_teacher[k[0]].append((a[k] - d[k]) - (af[k] - df[k]))
    if len(per_teacher) < 2:
        return float("nan"), float("nan"), len(per_teacher)
    dd = np.array([np.mean(v) for v in per_teacher.values()])
    if np.allclose(dd, dd[0]):  # no spread: the difference is what it is, exactly
        return float(dd.mean()), (1.0 if abs(dd[0]) < 1e-9 else 0.0), len(dd)
    return float(dd.mean()), float(stats.ttest_1samp(dd, 0.0).pvalue), len(dd)


def _label(b) -> str:
    return "full" if b == "full" else (f"{b // 1000}k" if b % 1000 == 0 and b >= 1000 else str(b))


CLAIMS = ("Amplitude VQC is viable but data-hungry", "Angle VQC is more variable at low budgets",
          "Classical D8 is insensitive to the budget")


def claims(rows: list[dict], bt: list[dict]) -> list[dict]:
    """The paper's budget claims, per env, each with a verdict (holds / partly / does not hold /
    untested) and the numbers behind it:

    1. *Amplitude VQC is viable but data-hungry*: viable = its full-budget mean within 20 % of |threshold|
       of the solved threshold or above it (CartPole >= 380, Acrobot >= -120: the paper calls its
       396.7 and -81.5 viable);
       data-hungry = it gets its CI above the threshold at some budget, a larger one than Classical D8 needs,
       or its gap to D8 widens significantly from the full to the smallest budget (the paired
       difference (amplitude - D8) at the smallest budget minus the same at the full budget, averaged
       over each teacher's replicas, over the teachers: negative with p < 0.05, one-sample t-test). A
       constant offset at every budget is not data hunger.
    2. *Angle VQC is more variable at low budgets*: its SD over teachers x replicas exceeds D8's at
       every budget up to half the full one, significantly at one at least (Brown-Forsythe over the runs,
       p below 0.05 divided by the number of those budgets: Bonferroni).
    3. *Classical D8 is insensitive to the budget*: its CI lies above the threshold at every budget and
       its mean at no budget falls more than 5 % of |full-budget mean| (CartPole: 25) below the full-budget mean.

    A claim whose inputs are missing gets the verdict ``untested`` with the reason (an env without a
    solved threshold, fewer than ``MIN_TEACHERS`` teachers, no budget up to half the full one).
    """
    from scipy import stats

    cell = {(r["env"], r["head"], r["budget"]): r for r in bt}
    solved = smallest_solved(bt)
    out = []
    for env in _envs(rows):
        budgets = sorted({r["budget"] for r in bt if r["env"] == env and r["budget"] != "full"})
        if not budgets or not all((env, h, "full") in cell for h in ("d8",)):
            continue
        thr = threshold_of(env)
        teachers = len({r["teacher_seed"] for r in rows if r["env"] == env})
        why = ("no solved threshold" if thr is None else
               f"{teachers} teachers (a CI needs {MIN_TEACHERS})" if teachers < MIN_TEACHERS else None)
        if why is not None:
            for claim in CLAIMS:
                out.append({"env": env, "claim": claim, "verdict": "untested", "evidence": why})
            continue
        full_steps = cell[(env, "d8", "full")]["steps"]
        low = [b for b in budgets if b <= full_steps / 2]
        order = budgets + ["full"]

        def rank(b):
            return len(order) if b is None else order.index(b)

        # 1. amplitude
        if (env, "amplitude", "full") in cell:
            amp = cell[(env, "amplitude", "full")]
            viable = amp["mean"] >= thr - VIABLE * abs(thr)
            d, p, n = _widening(rows, env, budgets[0])
            # needing a larger budget than D8 means reaching the threshold at some budget, later than D8
            later = solved.get((env, "amplitude")) is not None and \
                rank(solved.get((env, "amplitude"))) > rank(solved.get((env, "d8")))
            widens = not np.isnan(p) and p < 0.05 and d < 0
            hungry = later or widens
            verdict = "holds" if viable and hungry else ("partly" if viable or hungry else "does not hold")
            out.append({"env": env, "claim": CLAIMS[0], "verdict": verdict, "evidence":
                        f"full-budget mean {amp['mean']:.1f} (CI [{amp['ci_low']:.1f}, {amp['ci_high']:.1f}]), viable from "
                        f"{thr - VIABLE * abs(thr):g}: {'yes' if viable else 'no'}; "
                        f"smallest budget with CI above it: amplitude {_label(solved[(env, 'amplitude')]) if solved.get((env, 'amplitude')) is not None else 'none'}, "
                        f"D8 {_label(solved[(env, 'd8')]) if solved.get((env, 'd8')) is not None else 'none'}; "
                        f"gap to D8 at {_label(budgets[0])} minus at full: {d:+.1f} (paired over {n}, p = {p:.3g})"})
        # 2. angle
        if (env, "angle", "full") in cell and not low:
            out.append({"env": env, "claim": CLAIMS[1], "verdict": "untested",
                        "evidence": f"no budget up to half the full one ({full_steps / 2:.0f} steps)"})
        if (env, "angle", "full") in cell and low:
            parts, bigger, significant = [], True, False
            for b in low:
                a_vals = [r["selected"] for r in rows if r["env"] == env and r["head"] == "angle" and _budget_of(r) == b]
                d_vals = [r["selected"] for r in rows if r["env"] == env and r["head"] == "d8" and _budget_of(r) == b]
                if len(a_vals) < 2 or len(d_vals) < 2:
                    continue
                sa, sd = float(np.std(a_vals, ddof=1)), float(np.std(d_vals, ddof=1))
                p = 1.0 if np.allclose(a_vals, a_vals[0]) and np.allclose(d_vals, d_vals[0]) else \
                    float(stats.levene(a_vals, d_vals, center="median").pvalue)
                bigger &= sa > sd
                significant |= sa > sd and p < 0.05 / len(low)
                parts.append(f"{_label(b)}: SD {sa:.1f} vs {sd:.1f} (p = {p:.3g})")
            verdict = "holds" if bigger and significant else ("partly" if bigger or significant else "does not hold")
            verdict = verdict if parts else "untested"
            out.append({"env": env, "claim": CLAIMS[1], "verdict": verdict,
                        "evidence": "angle vs D8, " + "; ".join(parts)})
        # 3. D8
        full = cell[(env, "d8", "full")]
        drops = {b: full["mean"] - cell[(env, "d8", b)]["mean"] for b in budgets if (env, "d8", b) in cell}
        allowed = 0.05 * abs(full["mean"])
        every = all(cell[(env, "d8", b)]["above_threshold"] for b in drops)
        worst = max(drops, key=drops.get)
        small = drops[worst] <= allowed
        verdict = "holds" if every and small else ("partly" if every or small else "does not hold")
        out.append({"env": env, "claim": CLAIMS[2], "verdict": verdict, "evidence":
                    f"CI above {thr:g} at {'every budget' if every else 'not every budget'} (smallest: "
                    f"{_label(solved[(env, 'd8')]) if solved.get((env, 'd8')) is not None else 'none'}); largest drop from the full budget's "
                    f"{full['mean']:.1f}: {drops[worst]:.1f} at {_label(worst)} (allowed {allowed:.1f})"})
    return out


def markdown_budget(bt: list[dict]) -> str:
    lines = ["| Environment | Variant | Budget | Steps (mean) | n | Return (mean ± SD) | 95% CI (teachers × replicas) | Above threshold |",
             "|---|---|---|---|---|---|---|---|"]
    for r in bt:
        ci = "—" if np.isnan(r["ci_low"]) else f"[{r['ci_low']:.1f}, {r['ci_high']:.1f}]"
        lines.append(f"| {env_label(r['env'])} | {LABELS[r['head']]} | {_label(r['budget'])} | {r['steps']:.0f} | "
                     f"{r['n']} | {fmt(r['mean'], r['sd'])} | {ci} | {'yes' if r['above_threshold'] else 'no'} |")
    return "\n".join(lines)


def markdown_smallest(bt: list[dict]) -> str:
    solved = smallest_solved(bt)
    lines = ["| Environment | Variant | Smallest budget with CI above threshold |", "|---|---|---|"]
    for (env, head), b in solved.items():
        lines.append(f"| {env_label(env)} | {LABELS[head]} | {'none' if b is None else _label(b)} |")
    return "\n".join(lines)


def markdown_claims(cl: list[dict]) -> str:
    lines = ["| Environment | Claim (the paper) | Here | Numbers |", "|---|---|---|---|"]
    for c in cl:
        lines.append(f"| {env_label(c['env'])} | {c['claim']} | **{c['verdict']}** | {c['evidence']} |")
    return "\n".join(lines)


def tables(rows: list[dict], seed: int = 0) -> tuple[list[dict], list[dict]]:
    full = [r for r in rows if r["budget"] is None]
    by = defaultdict(list)
    for r in full:
        by[(r["env"], r["head"])].append(r)
    t2, t3 = [], []
    for env in _envs(rows):
        d8 = {(r["teacher_seed"], r["replica"]): r["selected"] for r in by.get((env, "d8"), [])}
        for head in HEAD_ORDER:
            rs = by.get((env, head))
            if not rs:
                continue
            sel = np.array([r["selected"] for r in rs])
            fin = np.array([r["final"] for r in rs])
            lo, hi = bootstrap_ci(sel, seed=seed)
            mine = {(r["teacher_seed"], r["replica"]): r["selected"] for r in rs}
            p = paired_test(mine, d8) if head != "d8" else float("nan")
            t2.append({"env": env, "head": head, "n": len(rs), "selected_mean": sel.mean(), "selected_sd": sel.std(ddof=1) if len(rs) > 1 else 0.0,
                       "final_mean": fin.mean(), "final_sd": fin.std(ddof=1) if len(rs) > 1 else 0.0,
                       "drift": float((sel - fin).mean()), "ci_low": lo, "ci_high": hi, "p_vs_d8": p,
                       "solved_share": _solved_share(sel, env)})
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
        lines.append(f"| {env_label(r['env'])} | {LABELS[r['head']]} | {r['n']} | {fmt(r['selected_mean'], r['selected_sd'])} | "
                     f"{fmt(r['final_mean'], r['final_sd'])} | {r['drift']:.1f} | {ci} | {p} |")
    return "\n".join(lines)


def markdown_t3(t3: list[dict]) -> str:
    lines = ["| Environment | Variant | Head params | Red. (%) | Train (min, median) | Circuit sim. (%) |",
             "|---|---|---|---|---|---|"]
    for r in t3:
        red = "—" if r["head"] == "d512" else f"{r['reduction']:.1f}"
        q = "—" if r["quantum_pct"] is None else f"{r['quantum_pct']:.1f}"
        lines.append(f"| {env_label(r['env'])} | {LABELS[r['head']]} | {r['params']} | {red} | {r['train_min_median']:.2f} | {q} |")
    return "\n".join(lines)


def _panels(plt, envs: list[str]):
    fig, axes = plt.subplots(1, len(envs), figsize=(5.5 * len(envs), 4), squeeze=False)
    return fig, list(axes[0])


def figures(rows: list[dict], t2: list[dict], bt: list[dict], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    if bt:
        envs = [e for e in _envs(rows) if any(r["env"] == e for r in bt)]
        fig, axes = _panels(plt, envs)
        for ax, env in zip(axes, envs):
            ticks = {}
            for head in HEAD_ORDER:
                pts = [r for r in bt if r["env"] == env and r["head"] == head]
                if not pts:
                    continue
                xs = [r["steps"] for r in pts]
                line = ax.plot(xs, [r["mean"] for r in pts], marker="o", label=LABELS[head])[0]
                if not any(np.isnan(r["ci_low"]) for r in pts):
                    ax.fill_between(xs, [r["ci_low"] for r in pts], [r["ci_high"] for r in pts], alpha=0.2,
                                    color=line.get_color(), lw=0)
                for r in pts:
                    ticks.setdefault(_label(r["budget"]), r["steps"])
            if threshold_of(env) is not None:
                ax.axhline(threshold_of(env), ls="--", color="grey", lw=1, label=f"solved ({threshold_of(env):g})")
            ax.set_xscale("log")
            ax.set_xticks(list(ticks.values()))
            ax.set_xticklabels(list(ticks))
            ax.minorticks_off()
            ax.set_title(env_label(env))
            ax.set_xlabel("KD budget (recorded steps, log scale; 'full': the whole bag)")
            ax.set_ylabel("return (mean, 95 % CI over teachers × replicas)")
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "budget.png", dpi=120)
        plt.close(fig)
        made.append("budget.png")
    if t2:
        envs = [e for e in _envs(rows) if any(r["env"] == e for r in t2)]
        fig, axes = _panels(plt, envs)
        red = {(r["env"], r["head"]): r["reduction_vs_d512"] for r in rows}
        for ax, env in zip(axes, envs):
            for r in [x for x in t2 if x["env"] == env]:
                ax.errorbar(red[(env, r["head"])], r["selected_mean"], yerr=r["selected_sd"], marker="o", capsize=3,
                            label=LABELS[r["head"]])
            if threshold_of(env) is not None:
                ax.axhline(threshold_of(env), ls="--", color="grey", lw=1)
            ax.set_title(env_label(env))
            ax.set_xlabel("trainable head parameter reduction vs D512 (%)")
            ax.set_ylabel("selected return")
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "tradeoff.png", dpi=120)
        plt.close(fig)
        made.append("tradeoff.png")
    return made


def _scope(rows: list[dict]) -> str:
    budgets = sorted({_budget_of(r) for r in rows}, key=lambda b: float("inf") if b == "full" else b)
    return (f"envs {', '.join(_envs(rows))}; heads {', '.join(h for h in HEAD_ORDER if any(r['head'] == h for r in rows))}; "
            f"teachers {len({(r['env'], r['teacher_seed']) for r in rows})}; budgets {', '.join(map(_label, budgets))}; "
            f"replicas {len({r['replica'] for r in rows})}")


def report(root: str | Path, out: str | Path, seed: int = 0) -> dict:
    """Tables, budget study, claims and figures of the results under ``root`` into ``out``; ``seed``: the
    bootstrap resampling of every CI (0, as the committed reports)."""
    root, out = Path(root), Path(out)
    if not root.is_dir():
        raise VkdError(f"{root} is not a directory", "pass the `out` folder of a sweep (e.g. runs/paper_main)")
    rows = collect(root)
    if not rows:
        raise VkdError(f"no result.json under {root}", "run `vkd sweep CONFIG` (or `vkd distill`) first")
    out.mkdir(parents=True, exist_ok=True)
    t2, t3 = tables(rows, seed)
    bt = budget_table(rows, seed)
    cl = claims(rows, bt)
    written, missing = [], []
    if t2:
        _write_csv(out / "table2.csv", t2)
        _write_csv(out / "table3.csv", t3)
        (out / "table2.md").write_text(markdown_t2(t2) + "\n")
        (out / "table3.md").write_text(markdown_t3(t3) + "\n")
        written += ["table2", "table3"]
    else:
        missing.append("Tables 2 and 3 need full-budget runs (budget `full` in the sweep config): none found")
    if bt:
        _write_csv(out / "budget.csv", bt)
        (out / "budget.md").write_text(markdown_budget(bt) + "\n\n" + markdown_smallest(bt) + "\n\n"
                                       + (markdown_claims(cl) if cl else "") + "\n")
        written.append("budget")
    else:
        missing.append("the budget study needs runs at reduced budgets (e.g. `budgets: [1000, 4000, full]`): none found")
    if bt and not cl:
        missing.append("the budget claims need Classical D8 at the full budget and at reduced budgets")
    pics = figures(rows, t2, bt, out)
    page = ["# vkd results", "", f"From {len(rows)} runs under `{root}` ({_scope(rows)}).", ""]
    if seed:  # the committed reports are seed 0's; any other is said
        page += [f"Bootstrap seed of every CI: {seed} (`vkd report --seed`).", ""]
    if missing:
        page += ["**Missing**: " + "; ".join(missing) + ".", ""]
    if t2:
        page += ["## Main comparison (full budget)", "", markdown_t2(t2), "",
                 "Mean ± SD over teacher seeds × replicas; 95 % CI: bootstrap of the mean (10 000 resamples); "
                 "p: paired t-test of selected return against Classical (D8) with the same teachers.", "",
                 "## Computational trade-offs", "", markdown_t3(t3), ""]
    if bt:
        page += ["## Budget study", "", markdown_budget(bt), "",
                 "95 % CI: cluster bootstrap over teachers (each resampled teacher brings all its replicas), 10 000 "
                 "resamples. 'Above threshold': the CI's lower end is at or above the solved threshold.", "",
                 markdown_smallest(bt), ""]
        if cl:
            page += ["### The paper's budget claims, tested", "", markdown_claims(cl), "",
                     "The tests are defined in `vkd_train.learn.report.claims`.", ""]
    page += [f"![{p}]({p})" for p in pics]
    (out / "report.md").write_text("\n".join(page) + "\n")
    return {"runs": len(rows), "table2": t2, "table3": t3, "budget": bt, "claims": cl, "figures": pics,
            "written": written, "missing": missing, "scope": _scope(rows)}


# ------------------------------------------------------------------------- fine-tuning runs (vkd warmstart)
def is_finetune_result(r: dict) -> bool:
    return "curve" in r and "steps_to_threshold" in r


def collect_finetune(root: Path) -> list[dict]:
    rows = []
    for f in sorted(root.rglob("result.json")):
        r = _read_result(f)
        if not is_finetune_result(r):
            continue
        parts = {p[:5]: p for p in f.parts if p.startswith(("teach", "start"))}
        start = parts.get("start", "start?")[5:]
        teacher = int(parts["teach"][7:]) if parts.get("teach", "")[7:].isdigit() else None
        rows.append({**r, "start_kind": start, "teacher_seed": teacher, "replica": r["config"]["seed"], "file": str(f)})
    return rows


def _start_label(s: str) -> str:
    return "random head" if s == "random" else f"KD {_label(int(s))} student" if s.isdigit() else s


def _order(s: str) -> float:
    return float("inf") if not s.isdigit() else int(s)


def finetune_report(root: Path, out: Path, seed: int = 0) -> dict:
    """``finetune.md`` / ``finetune.csv`` (return at the start and the end, env steps to the threshold)
    and ``finetune.png`` (curves with 95 % CI bands over teachers x replicas)."""
    rows = collect_finetune(root)
    if not rows:
        raise VkdError(f"no fine-tuning result.json under {root}", "run `vkd warmstart CONFIG` first")
    out.mkdir(parents=True, exist_ok=True)
    table = []
    groups = defaultdict(list)
    for r in rows:
        groups[(r["env"], r["head"], r["start_kind"])].append(r)
    for (env, head, start), rs in sorted(groups.items(), key=lambda kv: (_envs(rows).index(kv[0][0]),
                                                                         list(LABELS).index(kv[0][1]), _order(kv[0][2]))):
        def ci(key):
            by = defaultdict(list)
            for r in rs:
                by[r["teacher_seed"]].append(key(r))
            vals = [v for vs in by.values() for v in vs]
            return float(np.mean(vals)), *cluster_ci(by, seed=seed)

        s_mean, s_lo, s_hi = ci(lambda r: r["curve"][0]["mean"])
        f_mean, f_lo, f_hi = ci(lambda r: r["final"])
        reached = [r["steps_to_threshold"] for r in rs]
        hit = [x for x in reached if x is not None]
        table.append({"env": env, "head": head, "start": start, "n": len(rs), "start_mean": s_mean, "start_ci_low": s_lo,
                      "start_ci_high": s_hi, "final_mean": f_mean, "final_ci_low": f_lo, "final_ci_high": f_hi,
                      "reached": len(hit), "steps_to_threshold_median": float(np.median(hit)) if hit else None,
                      "steps_to_threshold_max": max(hit) if hit else None, "env_steps": rs[0]["env_steps"],
                      "env_steps_per_s_median": float(np.median([r["env_steps_per_s"] for r in rs]))})
    _write_csv(out / "finetune.csv", table)
    lines = ["| Environment | Variant | Start | n | Return at start (95% CI) | After RL (95% CI) | Reached threshold | "
             "Env steps to threshold (median, max) | Env steps/s (median) |", "|---|---|---|---|---|---|---|---|---|"]
    for t in table:
        steps = "—" if t["steps_to_threshold_median"] is None else \
            f"{t['steps_to_threshold_median']:.0f}, {t['steps_to_threshold_max']:.0f}"
        lines.append(f"| {env_label(t['env'])} | {LABELS[t['head']]} | {_start_label(t['start'])} | {t['n']} | "
                     f"{t['start_mean']:.1f} [{t['start_ci_low']:.1f}, {t['start_ci_high']:.1f}] | "
                     f"{t['final_mean']:.1f} [{t['final_ci_low']:.1f}, {t['final_ci_high']:.1f}] | {t['reached']}/{t['n']} | "
                     f"{steps} | {t['env_steps_per_s_median']:.0f} |")
    md = "\n".join(lines)
    (out / "finetune.md").write_text(md + "\n")
    finetune_figure(rows, out / "finetune.png", seed)
    page = ["# Warm start: PPO from distilled students", "", f"From {len(rows)} `vkd finetune` runs under `{root}`"
            + (f" (bootstrap seed of every CI: {seed})." if seed else "."), "",
            md, "", "Return at start: the curve's first point (greedy, before any update); after RL: the final evaluation. "
            "Env steps to threshold: the first curve point whose greedy return reaches the solved threshold "
            "(runs that never did are left out of the median and counted in 'Reached'). 95 % CI: cluster bootstrap "
            "over teachers.", "", "![finetune.png](finetune.png)"]
    (out / "report.md").write_text("\n".join(page) + "\n")
    return {"runs": len(rows), "table": table, "markdown": md}


def finetune_figure(rows: list[dict], path: Path, seed: int = 0) -> None:
    labels, envs = LABELS, _envs(rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    heads = [h for h in labels if any(r["head"] == h for r in rows)]
    fig, axes = plt.subplots(len(heads), len(envs), figsize=(5.5 * len(envs), 3.6 * len(heads)), squeeze=False)
    for i, head in enumerate(heads):
        for j, env in enumerate(envs):
            ax = axes[i][j]
            for start in sorted({r["start_kind"] for r in rows}, key=_order):
                rs = [r for r in rows if r["env"] == env and r["head"] == head and r["start_kind"] == start]
                if not rs:
                    continue
                xs = [e["env_steps"] for e in rs[0]["curve"]]
                means, lows, highs = [], [], []
                for k in range(len(xs)):
                    by = defaultdict(list)
                    for r in rs:
                        if k < len(r["curve"]):
                            by[r["teacher_seed"]].append(r["curve"][k]["mean"])
                    vals = [v for vs in by.values() for v in vs]
                    lo, hi = cluster_ci(by, seed=seed)
                    means.append(np.mean(vals)), lows.append(lo), highs.append(hi)
                line = ax.plot(xs, means, marker=".", label=_start_label(start))[0]
                if not any(np.isnan(lows)):
                    ax.fill_between(xs, lows, highs, alpha=0.2, color=line.get_color(), lw=0)
            thr = next((r["threshold"] for r in rows if r["env"] == env and r.get("threshold") is not None), None)
            if thr is not None:
                ax.axhline(thr, ls="--", color="grey", lw=1, label=f"solved ({thr:g})")
            ax.set_title(f"{env_label(env)}: {labels[head]}")
            ax.set_xlabel("PPO env steps")
            ax.set_ylabel("greedy return (mean, 95 % CI)")
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    root = Path(args.results_dir)
    finetune = collect_finetune(root) if root.is_dir() else []
    if finetune and not collect(root):  # a folder of `vkd finetune` runs
        w = finetune_report(root, Path(args.out), args.seed)
        print(w["markdown"])
        print(f"\nwrote {args.out}/report.md, finetune (.md, .csv) and finetune.png from {w['runs']} fine-tuning runs")
        return 0
    r = report(args.results_dir, args.out, args.seed)
    if finetune:  # a folder that mixes kinds: those are not in these tables
        print(f"note: {len(finetune)} vkd finetune results under {root} are not in this report; run "
              "`vkd report` on their own folder", file=sys.stderr)
    if r["table2"]:
        print(markdown_t2(r["table2"]))
        print()
        print(markdown_t3(r["table3"]))
        print()
    if r["budget"]:
        print(markdown_smallest(r["budget"]))
        print()
        if r["claims"]:
            print(markdown_claims(r["claims"]))
            print()
    for m in r["missing"]:
        print(f"missing: {m}")
    tables_ = ", ".join(f"{t} (.md, .csv)" for t in r["written"]) or "no tables"
    print(f"wrote {args.out}/report.md, {tables_} and {', '.join(r['figures']) or 'no figures'} from {r['runs']} runs "
          f"({r['scope']})")
    return 0
