"""``vkd resources``: what a QPU would cost for a VQC head on a device model (an IBM fake backend).

The head's circuit for a generic sample (``vkd_policy.device.random_inputs``, ``--seed``) is transpiled to
the device model (``seed_transpiler=--seed``, ``--optimization-level``): its depth, 2-qubit gates and the
SWAPs routing inserted (the amplitude head's 512-amplitude state preparation included, and also shown on its
own: it is not free on hardware), its duration from the calibration (the longest path through the gate
durations, measurement included), and the wall time per action at ``--shots`` shots with the backend's
repetition delay between shots, against CartPole's 50 Hz and Acrobot's 5 Hz. The numbers come from
:func:`vkd_policy.device.resources`; this module prints them.
"""
from __future__ import annotations

import argparse
import json


def _us(seconds: float) -> str:
    return f"{seconds * 1e6:,.1f} us"


def format_table(r: dict) -> str:
    """The text table of a :func:`vkd_policy.device.resources` result."""
    lines = [f"{r['head']} head ({r['qubits']} qubits) on {r['device']} ({r['device_qubits']} qubits), "
             f"optimization level {r['optimization_level']}, seed {r['seed']}",
             f"  layout (wire -> qubit) {' '.join(map(str, r['layout']))}; measured on "
             f"{' '.join(map(str, r['measured_on']))}; {r['physical_qubits_used']} physical qubits used"]
    two = ", ".join(f"{k}" for k in r["gate_counts"] if k not in ("sx", "x", "rz", "measure", "reset", "delay"))
    rows = [("transpiled depth", f"{r['depth']}"),
            (f"2-qubit gates ({two or '-'})", f"{r['two_qubit_gates']}   (2-qubit depth {r['two_qubit_depth']})"),
            ("SWAPs inserted by routing", f"{r['swaps']}"),
            ("1-qubit gates", f"{r['one_qubit_gates']}   (+ {r['virtual_rz']} virtual rz)")]
    prep = r.get("preparation")
    if prep:
        rows.append(("  of which state preparation", f"{prep['two_qubit_gates']} 2-qubit gates, {prep['swaps']} SWAPs, "
                                                        f"depth {prep['depth']}, {_us(prep['duration_s'])}"))
    rows += [("estimated success (prod of 1 - error, gates and readout)", f"{r['estimated_fidelity']:.3g}"),
             ("duration (calibrated, with measurement)", _us(r["duration_s"])),
             ("repetition delay (backend default)", _us(r["rep_delay_s"]) if r["rep_delay_s"] is not None
              else "not in this backend's configuration (taken as 0)"),
             ("per shot", _us(r["per_shot_s"])),
             (f"per action at {r['shots']} shots", f"{r['per_action_s'] * 1e3:,.1f} ms = {r['actions_per_s']:.3g} actions/s")]
    width = max(len(k) for k, _ in rows)
    lines += [f"  {k:<{width}}  {v}" for k, v in rows]
    for env, c in r["control"].items():
        verdict = "sustained" if c["sustained"] else "NOT sustained"
        lines.append(f"  {env} at {c['hz']:g} Hz: {verdict} (at most {c['max_shots']} shots per action fit)")
    lines.append("  (not counted: job submission and queueing, the encoder, and compiling each action's circuit: "
                 "a parametric circuit transpiled once, its angles bound per action)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from vkd_policy import device

    result = device.resources(args.head, args.device_model, shots=args.shots, seed=args.seed,
                              optimization_level=args.optimization_level)
    print(json.dumps(result, indent=2) if args.json else format_table(result))
    return 0
