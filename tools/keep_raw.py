#!/usr/bin/env python3
"""Copy every result.json under a results folder into a docs raw/ folder, same relative paths, as
compact JSON (the numbers unchanged), so `vkd report DST --out ...` regenerates the committed report.

    tools/keep_raw.py runs/budget docs/results/budget/raw
"""
import json
import sys
from pathlib import Path


def main(src: str, dst: str) -> int:
    src_p, dst_p = Path(src), Path(dst)
    files = sorted(src_p.rglob("result.json"))
    if not files:
        print(f"no result.json under {src_p}", file=sys.stderr)
        return 2
    for f in files:
        out = dst_p / f.relative_to(src_p)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(json.loads(f.read_text()), separators=(",", ":")) + "\n")
    print(f"kept {len(files)} results in {dst_p}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    sys.exit(main(sys.argv[1], sys.argv[2]))
