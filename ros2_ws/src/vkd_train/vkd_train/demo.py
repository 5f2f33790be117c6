"""``vkd demo``: the staged pipeline at small scale, as far as the project reaches today.

Each stage either runs or says plainly that it is still missing; the demo exits 0 only
when every stage it attempted worked.
"""
from __future__ import annotations

import argparse

STAGES = [
    ("teacher", "a shipped teacher checkpoint (models/teachers/)", "issue #5"),
    ("record", "record teacher episodes into an MCAP bag over ROS 2", "issue #6"),
    ("distill", "distil an Angle VQC head and a Classical D8 control", "issue #7"),
    ("deploy", "deploy each with env_node + head_node and compare returns", "issue #8"),
]


def run(args: argparse.Namespace) -> int:
    print("vkd demo: set-up is complete (venv, pinned dependencies, colcon workspace, ros2 command).")
    print("Still missing, so not run:")
    for name, what, issue in STAGES:
        print(f"  - {name:8s} {what}  [{issue}]")
    return 0
