#!/usr/bin/env python3
"""Prints the README's teacher table (like the paper's Table 1) from the shipped checkpoints' metadata."""
import json
from pathlib import Path

import numpy as np
import torch

root = Path(__file__).resolve().parents[1] / "models" / "teachers"
for env in ("cartpole", "acrobot"):
    rows = []
    for path in sorted(root.glob(f"{env}_seed*.pt")):
        meta = json.loads(torch.load(path, weights_only=True)["metadata"])
        c = meta["config"]
        wall = c["wall_s"]
        log = path.with_suffix(".train.jsonl")
        if log.is_file():  # the stages' own times, resumed runs included
            events = [json.loads(line) for line in log.read_text().splitlines()]
            # from the first start of this configuration (an abandoned earlier configuration does not count)
            first = next(i for i, e in enumerate(events) if e["event"] == "start" and e.get("preprocess") == c.get("preprocess"))
            events = events[first:]
            wall = sum(e.get("wall_s", 0.0) for e in events if e["event"] in ("state_teacher", "bootstrap", "finetune", "direct")
                       and e.get("status") != "resumed")
        rows.append((c["seed"], c["route"], c["env_steps"], wall, c["eval_mean"], c["eval_std"]))
    if not rows:
        continue
    print(f"\n**{env}** (100 evaluation episodes each, seeds {rows[0][0]}..)\n")
    print("| seed | route | env steps | wall time (min, 1 thread) | return (mean ± SD) |\n|---|---|---|---|---|")
    for seed, route, steps, wall, mean, std in rows:
        print(f"| {seed} | {route} | {steps:,} | {wall / 60:.1f} | {mean:.1f} ± {std:.1f} |")
    means = np.array([r[4] for r in rows])
    print(f"| all | | | | {means.mean():.1f} ± {means.std(ddof=1) if len(means) > 1 else 0:.1f} (across teachers) |")
