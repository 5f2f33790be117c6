#!/usr/bin/env python3
"""Copy the distilled heads of a sweep into ``models/heads/`` with a manifest of their evaluations.

    vkd sweep configs/shipped_heads.yaml --jobs 2
    python tools/ship_heads.py runs/shipped [--seed 0] [--check-grid docs/results/raw]

For each (env, head) of teacher ``--seed`` the run's selected checkpoint (``best.pt`` when its
evaluation is at least the final one's, else ``final.pt``, as ``vkd distill`` selects) becomes
``models/heads/<env>_seed<N>_<head>.pt``; ``models/heads/manifest.json`` records for each the sha256
of the head and of its teacher, the KD dataset's sha256, every evaluation (mean, std, the 100 returns,
the evaluation seed) and the command that made it. With ``--check-grid`` each run must repeat the
paper grid's run of the same (env, teacher, head) : the same recorded episodes and
every one of the 200 evaluation returns equal, so the shipped heads play as the grid's did.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEADS = ("d512", "d16", "d8", "angle", "amplitude")
ENVS = ("cartpole", "acrobot")


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", type=Path, help="the sweep's out folder (runs/shipped)")
    ap.add_argument("--seed", type=int, default=0, help="teacher seed whose heads are shipped (default 0)")
    ap.add_argument("--out", type=Path, default=ROOT / "models" / "heads", help="where the heads go (models/heads)")
    ap.add_argument("--check-grid", default=str(ROOT / "docs" / "results" / "raw"),
                    help="the paper grid's result.json tree to compare with ('' to skip the check)")
    args = ap.parse_args(argv)
    grid_root = Path(args.check_grid) if args.check_grid else None
    manifest = {"made_by": "vkd sweep configs/shipped_heads.yaml --jobs 2; python tools/ship_heads.py runs/shipped",
                "teacher_seed": args.seed, "heads": {}}
    problems, copies = [], []
    for env in ENVS:
        teacher = ROOT / "models" / "teachers" / f"{env}_seed{args.seed}.pt"
        for head in HEADS:
            run = args.runs / env / f"teacher{args.seed}" / head / "budgetfull" / "rep0"
            result_path = run / "result.json"
            if not result_path.is_file():
                problems.append(f"{result_path} is missing (run the sweep first)")
                continue
            result = json.loads(result_path.read_text())
            evals = result["evaluations"]
            final, best = evals[-1], max(evals, key=lambda e: e["mean"])
            chosen = run / ("best.pt" if best["mean"] >= final["mean"] else "final.pt")
            if grid_root is not None:
                grid_path = grid_root / env / f"teacher{args.seed}" / head / "budgetfull" / "rep0" / "result.json"
                if not grid_path.is_file():
                    problems.append(f"{grid_path} is missing (pass --check-grid '' to ship without the check)")
                    continue
                grid = json.loads(grid_path.read_text())
                # the same episodes and every evaluation return equal (the KD dataset's hash covers float
                # features and logits, whose last bits can differ between two recordings of the same episodes)
                same = (grid["dataset"]["steps"] == result["dataset"]["steps"] and
                        grid["dataset"]["episodes"] == result["dataset"]["episodes"] and
                        [e["returns"] for e in grid["evaluations"]] == [e["returns"] for e in evals])
                if not same:
                    problems.append(f"{env}/{head}: this run does not repeat the paper grid's run "
                                    f"(grid selected {grid['selected']}, here {result['selected']})")
            name = f"{env}_seed{args.seed}_{head}.pt"
            copies.append((chosen, args.out / name))
            manifest["heads"][f"{env}/{head}"] = {
                "file": name, "sha256": sha256(chosen), "env": env, "head": head,
                "from": chosen.name, "teacher": str(teacher.relative_to(ROOT)), "teacher_sha256": sha256(teacher),
                "dataset_sha256": result["dataset"]["sha256"], "dataset_steps": result["dataset"]["steps"],
                "head_parameters": result["head_parameters"], "selected": result["selected"],
                "eval_seed": result["config"]["eval_seed"],
                "evaluations": [{k: e[k] for k in ("epoch", "mean", "std", "returns")} for e in evals],
                "shipped_epoch": (best if chosen.name == "best.pt" else final)["epoch"]}
            print(f"{env:9s} {head:10s} {result['selected']:8.2f}  <- {chosen}")
    if problems:  # nothing is copied unless every head passes: a shipped set is never half replaced
        print("ship_heads: " + "\n  ".join(["nothing shipped:"] + problems), file=sys.stderr)
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    for source, target in copies:
        shutil.copyfile(source, target)
    (args.out / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    print(f"wrote {args.out / 'manifest.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
