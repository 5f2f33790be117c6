"""``vkd robustness CONFIG --jobs N``: distilled VQC heads read out as hardware would, a resumable grid.

For every env x teacher seed x VQC head of CONFIG, the distilled student (``students``: a path
template with ``{env}``, ``{teacher_seed}``, ``{head}``, e.g. the budget study's full-budget heads) is
evaluated over ``episodes`` greedy episodes (episode k seeded ``seed + k``) at each read-out setting:

* ``exact``: the exact <Z> (infinite shots, no noise): the point both axes share;
* ``shots<N>`` for N in ``shots``: N joint shots per <Z>, no noise;
* ``depol<p>`` for p in ``noise``: depolarising with probability p after every 1- and 2-qubit gate
  (``NoiseModel`` spec ``depol=p,depol2=p``), the exact <Z> of the noisy state;
* ``device-<NAME>`` for NAME in ``device_models``: the exact <Z> under the fast route's effective model of
  that IBM fake backend (:mod:`vkd_policy.device`; the head's circuit transpiled to its calibration).

Each cell is what ``vkd evaluate --policy STUDENT --env ENV --episodes E --seed S`` plus ``--shots N``,
``--noise SPEC`` or ``--device-model NAME`` prints, episode by episode (the shots are drawn with a
generator seeded ``S``, as there). The classical ``reference`` head (default ``d8``) of each teacher is
evaluated once, exactly: a classical head has no read-out to degrade, so it is the flat line.

Every cell writes ``OUT/<env>/teacher<N>/<head>/<setting>/result.json`` (atomically); rerunning the
same command skips the cells with a result, a failed cell is retried once and listed in
``OUT/failures.json`` (the executors of :mod:`vkd_train.learn.sweep`). The cheap cells run first
(exact and shots, then noise and device models, whose density matrices cost 5-20 ms per frame), so an
interrupted grid has whole axes. ``vkd report OUT --out DIR`` then draws return against shots and
against noise with 95 % CIs over teachers (:func:`report`).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from vkd_env.errors import VkdError
from vkd_train.learn import sweep

FORMAT = "see configs/robustness.yaml for the format"
MAX_SEED = 2 ** 63 - 1
VQC_HEADS = ("angle", "amplitude")
DEFAULTS = {"shots": [1, 8, 64, 512, 4096], "noise": [1.0e-3, 1.0e-2, 5.0e-2], "device_models": [],
            "reference": "d8", "episodes": 100, "seed": 2_000_000}


@dataclass(frozen=True)
class Setting:
    """One read-out: ``shots`` 0 is the exact <Z>; ``noise`` a NoiseModel spec or ""; ``device_model`` a
    fake backend's class name or ""."""
    name: str
    axis: str  # exact | shots | noise | device
    shots: int = 0
    noise: str = ""
    device_model: str = ""
    depol: float = 0.0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Cell:
    """One evaluation; ``setting`` is a :class:`Setting`'s name (plain fields: failures.json lists them)."""
    env: str
    teacher_seed: int
    head: str
    setting: str

    def out(self, root: Path) -> Path:
        return root / self.env / f"teacher{self.teacher_seed}" / self.head / self.setting


def _probability(value, path: Path) -> float:
    try:
        p = float(value)  # YAML 1.1 reads "1e-3" as a string: taken as the number it spells
    except (TypeError, ValueError):
        p = float("nan")
    if isinstance(value, bool) or not 0.0 < p < 1.0:
        raise VkdError(f"{path}: noise {value!r} is not a depolarising probability in (0, 1)",
                       "list probabilities, e.g. noise: [1.0e-3, 1.0e-2, 5.0e-2] (0, the exact read-out, is always run)")
    return p


def settings(cfg: dict) -> list[Setting]:
    """The read-out settings, cheapest first: exact, shots, noise, device models."""
    out = [Setting("exact", "exact")]
    out += [Setting(f"shots{n}", "shots", shots=int(n)) for n in cfg["shots"]]
    out += [Setting(f"depol{p!r}", "noise", noise=f"depol={p!r},depol2={p!r}", depol=p) for p in cfg["noise"]]
    out += [Setting(f"device-{d}", "device", device_model=d) for d in cfg["device_models"]]
    return out


def load_config(path: str | Path) -> dict:
    """The grid's YAML with defaults filled in; a VkdError naming the key for anything a cell would trip on."""
    from vkd_policy.readout import MAX_SHOTS

    path = Path(path)
    if not path.is_file():
        raise VkdError(f"robustness config {path} not found", FORMAT)
    try:
        cfg = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise VkdError(f"{path} is not valid YAML: {error}", "fix the file") from None
    if not isinstance(cfg, dict):
        raise VkdError(f"{path} is not a mapping of settings", FORMAT)
    missing = [k for k in ("envs", "teacher_seeds", "heads", "students", "out") if k not in cfg]
    if missing:
        raise VkdError(f"{path} lacks {', '.join(missing)}", FORMAT)
    unknown = sorted(map(str, set(cfg) - {"name", "envs", "teacher_seeds", "heads", "students", "out", *DEFAULTS}))
    if unknown:
        raise VkdError(f"{path}: {', '.join(unknown)} is not a robustness setting",
                       f"use only name, envs, teacher_seeds, heads, students, out, {', '.join(DEFAULTS)}")
    cfg = {**DEFAULTS, **cfg}
    for key in ("envs", "teacher_seeds", "heads", "shots", "noise", "device_models"):
        if not isinstance(cfg[key], list) or (key in ("envs", "teacher_seeds", "heads") and not cfg[key]):
            raise VkdError(f"{path}: {key} must be a{' non-empty' if key in ('envs', 'teacher_seeds', 'heads') else ''} "
                           f"list, not {cfg[key]!r}", FORMAT)
    bad = [h for h in cfg["heads"] if h not in VQC_HEADS]
    if bad:
        raise VkdError(f"{path}: heads {bad} have no quantum read-out to vary",
                       f"list VQC heads ({', '.join(VQC_HEADS)}); the classical one is the `reference`")
    from vkd_policy.heads import HEAD_NAMES as HEADS

    if cfg["reference"] is not None and (cfg["reference"] in VQC_HEADS or cfg["reference"] not in HEADS):
        raise VkdError(f"{path}: reference {cfg['reference']!r} is not a classical head",
                       f"use one of {', '.join(h for h in HEADS if h not in VQC_HEADS)}, or null for none")
    if any(isinstance(t, bool) or not isinstance(t, int) for t in cfg["teacher_seeds"]):
        raise VkdError(f"{path}: teacher_seeds {cfg['teacher_seeds']} are not all integers", "e.g. teacher_seeds: [0, 1, 2, 3, 4]")
    for n in cfg["shots"]:
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_SHOTS:
            raise VkdError(f"{path}: shots {n!r} is not a shot count in 1..{MAX_SHOTS}",
                           "e.g. shots: [1, 8, 64, 512, 4096] (the exact read-out, infinite shots, is always run)")
    cfg["noise"] = [_probability(p, path) for p in cfg["noise"]]
    if cfg["device_models"]:
        from vkd_policy import device

        cfg["device_models"] = [device.resolve(d) for d in cfg["device_models"]]  # unknown: names the ones there are
        for name in cfg["device_models"]:  # a backend too small for a head: refused now, not when its cells come up
            for head in cfg["heads"]:
                device.check_fits(device.load_backend(name), head)
    for key in ("episodes", "seed"):
        v = cfg[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < (1 if key == "episodes" else 0):
            raise VkdError(f"{path}: {key}={v!r} is not a{' positive' if key == 'episodes' else ' non-negative'} integer",
                           FORMAT)
    if cfg["seed"] + cfg["episodes"] > MAX_SEED:
        raise VkdError(f"{path}: seed {cfg['seed']} + {cfg['episodes']} episodes passes {MAX_SEED} (2^63 - 1: the shots' "
                       "generator and the episodes take 64-bit seeds)", "use a smaller seed")
    for key in ("envs", "teacher_seeds", "heads", "shots", "noise", "device_models"):
        if len(set(map(str, cfg[key]))) != len(cfg[key]):
            raise VkdError(f"{path}: {key} lists a value twice", "list each once")
    for key, fields in (("students", ("env", "teacher_seed", "head")), ("out", ())):
        value = cfg[key]
        if not isinstance(value, str) or not value.strip():
            raise VkdError(f"{path}: {key} must be a path{' template' if fields else ''}, not {value!r}", FORMAT)
        try:
            value.format(**{f: 0 for f in fields})
        except (KeyError, IndexError, ValueError) as error:
            raise VkdError(f"{path}: {key} {value!r} is not a path template with {{env}}, {{teacher_seed}}, {{head}} "
                           f"({type(error).__name__}: {error})" if fields else
                           f"{path}: out {value!r} is not a plain path ({type(error).__name__}: {error})",
                           "e.g. students: runs/budget/{env}/teacher{teacher_seed}/{head}/budgetfull/rep0/best.pt"
                           if fields else "e.g. out: runs/robustness (no braces)") from None
    from vkd_env.envs import spec

    cfg["_env_ids"] = {e: spec(e).id for e in cfg["envs"]}  # an unknown env: refused here
    return cfg


def grid(cfg: dict) -> list[Cell]:
    """Every cell, the settings outermost (cheap axes first); the reference head once per teacher, exact."""
    cells = []
    for s in settings(cfg):
        for env in cfg["envs"]:
            for t in cfg["teacher_seeds"]:
                if s.axis == "exact" and cfg["reference"]:
                    cells.append(Cell(env, int(t), cfg["reference"], s.name))
                cells += [Cell(env, int(t), h, s.name) for h in cfg["heads"]]
    return cells


def student_of(cell: Cell, cfg: dict) -> Path:
    return sweep._resolve(cfg["students"], env=cell.env, teacher_seed=cell.teacher_seed, head=cell.head)


def check_students(cells: list[Cell], cfg: dict) -> None:
    """Every student exists and is a head of its kind for its env: refused before the first episode."""
    from vkd_policy import checkpoint

    seen = set()
    for c in cells:
        path = student_of(c, cfg)
        if path in seen:
            continue
        seen.add(path)
        if not path.is_file():
            raise VkdError(f"the {c.head} student of {c.env} teacher {c.teacher_seed}, {path}, does not exist",
                           "distil it first (e.g. vkd sweep configs/paper_budget.yaml), or point `students` at the heads")
        meta = checkpoint.load(path).metadata
        if meta["head"] != c.head or meta["env_id"] != cfg["_env_ids"][c.env]:
            raise VkdError(f"{path} holds a {meta['head']!r} head for {meta['env_id']}, not a {c.head!r} head for "
                           f"{cfg['_env_ids'][c.env]}", "fix the `students` template")


def check_done(cells: list[Cell], cfg: dict, root: Path) -> None:
    """Every result already under ``root`` is a complete robustness result evaluated as this grid evaluates
    (seed, episodes; for this grid's cells, the same student file and read-out): a folder never mixes two
    protocols, and a damaged cell is named (remove it to redo it) instead of counting as done."""
    from vkd_train.bags.provenance import file_sha256

    if not root.is_dir():
        return
    by_dir = {c.out(root): c for c in cells}
    named = {s.name: s for s in settings(cfg)}
    shas: dict[Path, str] = {}
    for f in sorted(root.rglob("result.json")):
        r = _load_result(f)
        c = by_dir.get(f.parent)
        want = {"seed": cfg["seed"], "episodes": cfg["episodes"]}
        if c is not None:
            path = student_of(c, cfg)
            if path not in shas:
                shas[path] = file_sha256(path)
            want.update(student_sha256=shas[path], env=c.env, head=c.head, teacher_seed=c.teacher_seed,
                        setting=named[c.setting].as_dict())
        got = {k: r.get(k) for k in want}
        if got != want:
            diff = ", ".join(f"{k} {got.get(k)!r} (now {v!r})" for k, v in want.items() if got.get(k) != v)
            raise VkdError(f"{f} was evaluated otherwise: {diff}",
                           f"use another `out` for this grid, or move {root} away to redo it")


def _write_atomic(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def evaluate_cell(cell: Cell, cfg: dict) -> dict:
    """One cell's result (the same numbers ``vkd evaluate`` prints for that student and read-out)."""
    import torch

    from vkd_policy import load_policy
    from vkd_policy.readout import configure_readout
    from vkd_train.bags.provenance import file_sha256
    from vkd_train.learn.evaluation import evaluate, policy_act

    torch.set_num_threads(1)
    path = student_of(cell, cfg)
    policy = load_policy(path)
    s = next(x for x in settings(cfg) if x.name == cell.setting)
    readout = configure_readout(policy.head, s.shots, s.noise, s.device_model, cfg["seed"])
    r = evaluate(policy_act(policy), cell.env, cfg["episodes"], cfg["seed"])
    return {"kind": "robustness", "env": cell.env, "env_id": cfg["_env_ids"][cell.env], "teacher_seed": cell.teacher_seed,
            "head": cell.head, "setting": s.as_dict(), "readout": readout, "student": str(path),
            "student_sha256": file_sha256(path), "episodes": cfg["episodes"], "seed": cfg["seed"], "mean": r["mean"],
            "std": r["std"], "returns": r["returns"], "lengths": r["lengths"], "steps": r["steps"], "wall_s": r["wall_s"]}


def run_one(cell: Cell, cfg: dict) -> dict:
    out = cell.out(sweep._root(cfg)) / "result.json"
    if out.is_file():
        return {"run": cell.__dict__, "status": "skipped"}
    r = evaluate_cell(cell, cfg)
    _write_atomic(out, r)
    return {"run": cell.__dict__, "status": "done", "selected": r["mean"], "seconds": r["wall_s"]}


def _attempt(cell: Cell, cfg: dict) -> dict:
    return sweep.attempt(run_one, cell, cfg)


def run(args: argparse.Namespace) -> int:
    """``vkd robustness``."""
    cfg = load_config(args.config)
    if getattr(args, "seed", None) is not None:
        cfg["seed"] = args.seed
    root = sweep._root(cfg)
    cells = grid(cfg)
    check_students(cells, cfg)
    todo = [c for c in cells if not (c.out(root) / "result.json").is_file()]
    check_done(cells, cfg, root)
    print(f"[robustness] {len(cells)} cells in {root} ({len(settings(cfg))} read-outs x {len(cfg['envs'])} envs x "
          f"{len(cfg['teacher_seeds'])} teachers x {len(cfg['heads'])} heads"
          f"{', plus the reference ' + cfg['reference'] if cfg['reference'] else ''}): "
          f"{len(cells) - len(todo)} done, {len(todo)} to run ({args.executor}, {args.jobs} jobs)", flush=True)
    root.mkdir(parents=True, exist_ok=True)
    (root / "robustness.yaml").write_text(yaml.safe_dump({k: v for k, v in cfg.items() if not k.startswith("_")},
                                                         sort_keys=False))
    code, wall = sweep.drive(todo, cfg, args, root, "robustness", _attempt)
    if code == 0:
        print(f"[robustness] all {len(cells)} cells have results in {root} ({wall / 60:.1f} min this time); "
              f"figures: vkd report {root} --out DIR")
    return code


# ------------------------------------------------------------------------------------------ the report
def is_result(r) -> bool:
    return isinstance(r, dict) and r.get("kind") == "robustness"


def _load_result(f: Path) -> dict:
    """One robustness result.json, checked for every field the report reads (a VkdError names the file)."""
    fix = "remove it (rerunning `vkd robustness` redoes its cell)"
    try:
        r = json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise VkdError(f"{f} is not a readable result ({type(error).__name__}: {error})", fix) from None
    if not is_result(r):
        raise VkdError(f"{f} is not a robustness result", f"{fix}; keep only `vkd robustness` cells in its folder")
    s = r.get("setting")
    number = (int, float)
    ok = (all(k in r for k in ("env", "teacher_seed", "head", "returns", "mean", "episodes", "seed", "wall_s"))
          and isinstance(s, dict) and s.get("axis") in ("exact", "shots", "noise", "device")
          and isinstance(s.get("name"), str) and isinstance(s.get("shots"), int) and isinstance(s.get("depol"), number)
          and isinstance(s.get("device_model"), str) and isinstance(r["returns"], list) and r["returns"]
          and all(isinstance(v, number) and not isinstance(v, bool) for v in [*r["returns"], r["mean"], r["wall_s"]])
          and isinstance(r["episodes"], int) and isinstance(r["seed"], int) and isinstance(r["teacher_seed"], int)
          and isinstance(r["env"], str) and isinstance(r["head"], str))
    if not ok:
        raise VkdError(f"{f} is not a complete robustness result", fix)
    return r


def collect(root: Path) -> list[dict]:
    """Every robustness result under ``root`` (a damaged one: a VkdError naming the file)."""
    rows = []
    for f in sorted(root.rglob("result.json")):
        try:
            r = json.loads(f.read_text())
        except (OSError, UnicodeDecodeError, ValueError):
            _load_result(f)  # unreadable: a VkdError naming it
        if is_result(r):
            rows.append({**_load_result(f), "file": str(f)})
    return rows


def _order(name: str, rows: list[dict]):
    s = next(r["setting"] for r in rows if r["setting"]["name"] == name)
    rank = {"exact": 0, "shots": 1, "noise": 2, "device": 3}[s["axis"]]
    return rank, s["shots"] if s["axis"] == "shots" else s["depol"], s["device_model"]


def table(rows: list[dict], seed: int = 0) -> list[dict]:
    """Per env, head and setting: the mean over teachers of each teacher's mean return, a 95 % bootstrap CI
    over teachers (:func:`vkd_train.learn.report.cluster_ci`), and the change against the exact read-out
    paired by teacher. ``seed``: the CIs' resampling."""
    from vkd_train.learn.report import HEAD_ORDER, _envs, cluster_ci

    groups = defaultdict(dict)
    for r in rows:
        groups[(r["env"], r["head"], r["setting"]["name"])][r["teacher_seed"]] = r
    out = []
    for env in _envs(rows):
        for head in [h for h in HEAD_ORDER if any(r["head"] == h and r["env"] == env for r in rows)]:
            names = sorted({n for (e, h, n) in groups if e == env and h == head}, key=lambda n: _order(n, rows))
            exact = groups.get((env, head, "exact"), {})
            for name in names:
                by = groups[(env, head, name)]
                means = {t: float(r["mean"]) for t, r in by.items()}
                lo, hi = cluster_ci({t: [m] for t, m in means.items()}, seed=seed)
                paired = [means[t] - float(exact[t]["mean"]) for t in means if t in exact]
                first = next(iter(by.values()))
                out.append({"env": env, "head": head, "setting": name, "axis": first["setting"]["axis"],
                            "shots": first["setting"]["shots"], "depol": first["setting"]["depol"],
                            "device_model": first["setting"]["device_model"], "teachers": len(by),
                            "episodes": first["episodes"], "mean": float(np.mean(list(means.values()))),
                            "sd_over_teachers": float(np.std(list(means.values()))), "ci_low": lo, "ci_high": hi,
                            "change_vs_exact": float(np.mean(paired)) if paired and name != "exact" else 0.0,
                            "wall_s_median": float(np.median([r["wall_s"] for r in by.values()]))})
    return out


def _setting_label(t: dict) -> str:
    if t["axis"] == "exact":
        return "exact ⟨Z⟩ (∞ shots, no noise)"
    if t["axis"] == "shots":
        return f"{t['shots']} shot{'' if t['shots'] == 1 else 's'}"
    if t["axis"] == "noise":
        return f"depolarising {t['depol']:g}"
    return f"{t['device_model']} (fast route)"


def markdown(tab: list[dict]) -> str:
    from vkd_env.envs import label as env_label
    from vkd_train.learn.report import LABELS

    lines = ["| Environment | Variant | Read-out | Teachers | Return (mean over teachers) | 95% CI | Change vs exact | "
             "Eval time (median s) |", "|---|---|---|---|---|---|---|---|"]
    for t in tab:
        ci = "—" if np.isnan(t["ci_low"]) else f"[{t['ci_low']:.1f}, {t['ci_high']:.1f}]"
        change = "—" if t["axis"] == "exact" else f"{t['change_vs_exact']:+.1f}"
        lines.append(f"| {env_label(t['env'])} | {LABELS.get(t['head'], t['head'])} | {_setting_label(t)} | {t['teachers']} | "
                     f"{t['mean']:.1f} ± {t['sd_over_teachers']:.1f} | {ci} | {change} | {t['wall_s_median']:.0f} |")
    return "\n".join(lines)


def figure(tab: list[dict], path: Path) -> None:
    """Per env: return against shots (log axis, the exact read-out at the right) and against depolarising
    probability (symlog axis, 0 at the left), each VQC head with its 95 % CI band; the reference head's
    exact return and the device models as dashed lines / markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vkd_env.envs import label as env_label
    from vkd_train.learn.report import LABELS, threshold_of

    envs = list(dict.fromkeys(t["env"] for t in tab))
    fig, axes = plt.subplots(len(envs), 2, figsize=(11, 3.9 * len(envs)), squeeze=False)
    for i, env in enumerate(envs):
        rows = [t for t in tab if t["env"] == env]
        vqc = [h for h in VQC_HEADS if any(t["head"] == h for t in rows)]
        ref = [t for t in rows if t["head"] not in VQC_HEADS]
        shot_counts = sorted({t["shots"] for t in rows if t["axis"] == "shots"})
        inf_x = (max(shot_counts) * 8) if shot_counts else 1.0
        for j, axis in enumerate(("shots", "noise")):
            ax = axes[i][j]
            for head in vqc:
                def x_of(t):  # the exact read-out: infinite shots (drawn at inf_x), no noise (0)
                    if t["axis"] == "exact":
                        return inf_x if axis == "shots" else 0.0
                    return t["shots"] if axis == "shots" else t["depol"]

                pts = sorted([t for t in rows if t["head"] == head and t["axis"] in ("exact", axis)], key=x_of)
                xs = [x_of(t) for t in pts]
                line = ax.plot(xs, [t["mean"] for t in pts], marker="o", label=LABELS[head])[0]
                if not any(np.isnan(t["ci_low"]) for t in pts):
                    ax.fill_between(xs, [t["ci_low"] for t in pts], [t["ci_high"] for t in pts], alpha=0.2,
                                    color=line.get_color(), lw=0)
                if axis == "noise":
                    for k, t in enumerate(t for t in rows if t["head"] == head and t["axis"] == "device"):
                        ax.axhline(t["mean"], ls=":", color=line.get_color(), lw=1.2,
                                   label=f"{LABELS[head]} on {t['device_model']}")
            for t in ref:
                ax.axhline(t["mean"], ls="-.", color="black", lw=1, label=f"{LABELS.get(t['head'], t['head'])} (exact)")
            thr = threshold_of(env)
            if thr is not None:
                ax.axhline(thr, ls="--", color="grey", lw=1, label=f"solved ({thr:g})")
            if axis == "shots":
                ax.set_xscale("log")
                ticks = shot_counts + [inf_x]
                ax.set_xticks(ticks)
                ax.set_xticklabels([str(n) for n in shot_counts] + ["∞"])
                ax.minorticks_off()
                ax.set_xlabel("shots per ⟨Z⟩ (log scale; ∞: the exact ⟨Z⟩), no noise")
            else:
                depols = sorted({t["depol"] for t in rows if t["axis"] == "noise"})
                ax.set_xscale("symlog", linthresh=min(depols) if depols else 1e-3)
                ax.set_xticks([0.0] + depols)
                ax.set_xticklabels(["0"] + [f"{p:g}" for p in depols])
                ax.minorticks_off()
                ax.set_xlabel("depolarising probability per gate (symlog), exact ⟨Z⟩")
            ax.set_title(f"{env_label(env)}: return against {'shots' if axis == 'shots' else 'noise'}")
            ax.set_ylabel("return (mean over teachers, 95 % CI)")
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_report(args: argparse.Namespace) -> int:
    """``vkd report``: a folder of robustness cells gets this report; any other folder the sweep/fine-tuning
    one (:func:`vkd_train.learn.report.run`), with a note when robustness cells sit beside its results."""
    from vkd_train.learn import report as sweep_report

    root = Path(args.results_dir)
    cells = collect(root) if root.is_dir() else []
    if cells and not sweep_report.collect(root) and not sweep_report.collect_finetune(root):
        w = report(root, Path(args.out), args.seed)
        print(w["markdown"])
        print(f"\nwrote {args.out}/report.md, robustness (.md, .csv) and robustness.png from {w['cells']} cells")
        return 0
    code = sweep_report.run(args)
    if cells:  # a folder that mixes kinds: those are not in these tables
        print(f"note: {len(cells)} vkd robustness results under {root} are not in this report; run `vkd report` on "
              "their own folder", file=sys.stderr)
    return code


def report(root: Path, out: Path, seed: int = 0) -> dict:
    """``robustness.md`` / ``robustness.csv`` and ``robustness.png`` in ``out``, with ``report.md``."""
    from vkd_train.learn.report import _write_csv

    rows = collect(root)
    if not rows:
        raise VkdError(f"no robustness result.json under {root}", "run `vkd robustness CONFIG` first")
    out.mkdir(parents=True, exist_ok=True)
    tab = table(rows, seed)
    _write_csv(out / "robustness.csv", tab)
    md = markdown(tab)
    (out / "robustness.md").write_text(md + "\n")
    figure(tab, out / "robustness.png")
    episodes = sorted({r["episodes"] for r in rows})
    page = ["# Robustness: distilled VQC heads read out as hardware would", "",
            f"From {len(rows)} cells under `{root}` ({', '.join(map(str, episodes))} episodes each, seeds "
            f"{rows[0]['seed']}..{f'; bootstrap seed of every CI: {seed}' if seed else ''}).", "", md, "",
            "Return: the mean over teachers of each teacher's mean return; 95 % CI: bootstrap over teachers (10 000 "
            "resamples, none with fewer than 3); change vs exact: the mean over teachers of (this read-out's mean - the "
            "exact read-out's mean), paired by teacher. Noise: depolarising with that probability after every 1- and "
            "2-qubit gate, exact ⟨Z⟩ of the noisy state. A device model: the fast route's effective model of that "
            "backend (docs/hardware.md), exact ⟨Z⟩.", "", "![robustness.png](robustness.png)"]
    (out / "report.md").write_text("\n".join(page) + "\n")
    return {"cells": len(rows), "table": tab, "markdown": md}
