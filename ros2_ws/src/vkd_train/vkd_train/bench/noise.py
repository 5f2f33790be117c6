"""``vkd bench noise``: the VQC heads' hardware-like read-outs (:mod:`vkd_policy.noise`) against PennyLane.

Side by side in one run, per head (angle 8 qubits, amplitude 9 qubits), per sample:

* exact noisy <Z> (density matrix, the channel rule of ``vkd_policy.noise``) against PennyLane
  ``default.mixed`` running the same circuit with the same channels (target >= 100x); the largest
  difference between the two is printed too;
* <Z> from 1024 joint shots against PennyLane ``default.qubit`` with ``shots=1024`` and ``qml.sample()``
  of all wires (target >= 100x).

PennyLane is slow here (default.mixed: seconds per sample), so it runs ``--samples`` samples per head
(default.qubit with shots: ten times as many; each PennyLane side keeps its fastest sample); vkd's side
runs a batch, timed in interleaved rounds on 1 and 2 torch threads, keeping the best (on shared cores
a descheduled worker thread stalls 2-thread ops, and this machine's speed drifts). Times are per sample.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch

from vkd_env.errors import VkdError
from vkd_policy import noise as vnoise
from vkd_policy.heads import circuit

TARGET = 100.0
SHOTS = 1024
DEFAULT_NOISE = "depol=1e-3,depol2=1e-2,amp=1e-3,phase=2e-3,readout=0.02/0.03"
QUBITS = {"angle": 8, "amplitude": 9}
BATCH = {"noisy": {"angle": 16, "amplitude": 4}, "shots": {"angle": 256, "amplitude": 256}}
ROUNDS = 4
THREADS = (1, 2)  # torch threads tried for vkd's side (this machine: 2 cores)


def _inputs(kind: str, batch: int, generator: torch.Generator) -> torch.Tensor:
    """Circuit inputs as a head makes them: angles pi*tanh(z), or normalised ReLU features."""
    n = QUBITS[kind]
    if kind == "angle":
        return math.pi * torch.tanh(torch.randn(batch, n, generator=generator, dtype=torch.float64))
    features = torch.relu(torch.randn(batch, 2 ** n, generator=generator, dtype=torch.float64))
    return features / features.norm(dim=1, keepdim=True).clamp_min(1e-12)


def measure(samples: int, seed: int, model: vnoise.NoiseModel) -> dict:
    g = torch.Generator().manual_seed(seed)
    rows = []
    for kind, n in QUBITS.items():
        weights = torch.rand(2, n, 2, generator=g, dtype=torch.float64) * 2 * math.pi
        noisy_x = _inputs(kind, max(BATCH["noisy"][kind], samples), g)
        shots_x = _inputs(kind, max(BATCH["shots"][kind], 10 * samples), g)
        w_np = weights.numpy()
        qfunc = circuit(kind, n)
        if not rows:  # warm PennyLane up (imports, device set-up) on the cheaper head's circuits, untimed
            vnoise.reference_expectations(qfunc, noisy_x[0].numpy(), w_np, None)
            vnoise.reference_samples(qfunc, shots_x[0].numpy(), w_np, SHOTS, seed)

        # vkd's side in interleaved rounds, on 1 and on 2 torch threads, each keeping its best round:
        # on shared cores a descheduled worker thread stalls a 2-thread op for a while
        best = {(what, t): float("inf") for what in ("noisy", "shots") for t in THREADS}
        shot_gen = torch.Generator().manual_seed(seed)
        jobs = {"noisy": (lambda: vnoise.expectations(kind, noisy_x, weights, noise=model), len(noisy_x)),
                "shots": (lambda: vnoise.expectations(kind, shots_x, weights, shots=SHOTS, generator=shot_gen),
                          len(shots_x))}
        threads = torch.get_num_threads()
        try:
            for r in range(ROUNDS):
                for t in THREADS:
                    torch.set_num_threads(t)
                    for what, (fn, size) in jobs.items():
                        if r == 0:
                            fn()  # warm-up (caches, first-call set-up)
                        start = time.perf_counter()
                        fn()
                        best[what, t] = min(best[what, t], (time.perf_counter() - start) / size)
        finally:
            torch.set_num_threads(threads)
        fastest = {what: min(THREADS, key=lambda t: best[what, t]) for what in jobs}
        fused_noisy, fused_shots = (best[what, fastest[what]] for what in ("noisy", "shots"))
        ours = vnoise.expectations(kind, noisy_x[:samples], weights, noise=model)
        ref_times, diffs = [], []
        for i in range(samples):
            start = time.perf_counter()
            ref = vnoise.reference_expectations(qfunc, noisy_x[i].numpy(), w_np, model)
            ref_times.append(time.perf_counter() - start)
            diffs.append(float(np.abs(np.asarray(ref) - ours[i].numpy()).max()))
        mixed = min(ref_times)
        qubit_times = []
        for i in range(10 * samples):
            start = time.perf_counter()
            vnoise.reference_samples(qfunc, shots_x[i].numpy(), w_np, SHOTS, seed + i)
            qubit_times.append(time.perf_counter() - start)
        qubit = min(qubit_times)
        rows.append({
            "head": kind, "qubits": n,
            "noisy": {"fused_per_sample_s": fused_noisy, "fused_batch": len(noisy_x), "fused_threads": fastest["noisy"],
                      "default_mixed_per_sample_s": mixed, "default_mixed_samples": len(ref_times),
                      "ratio": mixed / fused_noisy, "max_abs_diff": max(diffs)},
            "shots": {"shots": SHOTS, "fused_per_sample_s": fused_shots, "fused_batch": len(shots_x),
                      "fused_threads": fastest["shots"],
                      "default_qubit_per_sample_s": qubit, "default_qubit_samples": len(qubit_times),
                      "ratio": qubit / fused_shots},
        })
    met = all(r[k]["ratio"] >= TARGET for r in rows for k in ("noisy", "shots"))
    return {"rows": rows, "noise": model.spec(), "target_ratio": TARGET, "met": met, "rounds": ROUNDS}


def run(args: argparse.Namespace) -> int:
    try:
        model = vnoise.NoiseModel.parse(args.noise)
    except ValueError as error:
        raise VkdError(f"--noise: {error}") from None
    if not model.gate_noise:
        raise VkdError(f"--noise {args.noise!r} has no gate noise: the density-matrix comparison needs some")
    result = measure(args.samples, args.seed, model)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"noise: {result['noise']}   (vkd_policy.noise vs PennyLane, per sample; fused: best of {result['rounds']} rounds)")
    print(f"{'head':10s} {'what':22s} {'fused':>11s} {'PennyLane':>11s} {'ratio':>9s}  target >= {TARGET:.0f}x")
    for r in result["rows"]:
        a, b = r["noisy"], r["shots"]
        print(f"{r['head']:10s} {'noisy <Z> (exact)':22s} {a['fused_per_sample_s'] * 1e3:9.2f}ms "
              f"{a['default_mixed_per_sample_s']:9.2f}s {a['ratio']:8.0f}x  {'met' if a['ratio'] >= TARGET else 'NOT met'}"
              f"  (default.mixed; max |diff| {a['max_abs_diff']:.1e}; fused on {a['fused_threads']} thread(s))")
        print(f"{'':10s} {f'<Z> from {SHOTS} shots':22s} {b['fused_per_sample_s'] * 1e6:9.1f}us "
              f"{b['default_qubit_per_sample_s'] * 1e3:9.2f}ms {b['ratio']:8.0f}x  {'met' if b['ratio'] >= TARGET else 'NOT met'}"
              f"  (default.qubit, shots={SHOTS}; fused on {b['fused_threads']} thread(s))")
    print(f"all targets: {'met' if result['met'] else 'NOT met'}")
    return 0
