"""``vkd bench noise``: the VQC heads' hardware-like read-outs (:mod:`vkd_policy.noise`) against PennyLane.

Side by side in one run, per head (angle 8 qubits, amplitude 9 qubits), per sample:

* exact noisy <Z> (the channel rule of ``vkd_policy.noise``; at inference the Heisenberg-picture shortcut,
  its one-time pull-back per weights printed apart) against PennyLane ``default.mixed`` running the same
  circuit with the same channels (target >= 100x); the largest difference between the two is printed too,
  and the per-frame density matrix (the path with gradients, as training takes) on the same batch;
* <Z> from 1024 joint shots against PennyLane ``default.qubit`` with ``shots=1024`` and ``qml.sample()``
  of all wires (target >= 100x).

and a device row (``--device-model NAME``, default FakeTorino; ``none`` leaves it out): a head on an IBM fake
backend's calibration, the fast route (``vkd_policy.noise`` with the effective model of
``vkd_policy.device.effective_model``, ``--device-shots`` shots) against the qiskit-aer reference (the circuit
transpiled to the backend and run with the backend's noise model and the same shots; per sample, transpilation
included; the noise model is built once, untimed, and its build time printed), target >= 1000x. Its <Z> error
is printed against aer's density matrix of the same transpiled circuit (exact, no shots) and against the
reference's shots (as a z-score of the shot noise).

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
DEVICE_TARGET = 1000.0
DEVICE_TARGET_HEADS = ("angle",)  # the target is the issue's: one 8-qubit circuit (the amplitude row is shown, unjudged)
DEVICE_BATCH = 16  # samples per fast-route call in the device row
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
        best = {(what, t): float("inf") for what in ("noisy", "density", "shots") for t in THREADS}
        shot_gen = torch.Generator().manual_seed(seed)
        vnoise._OBSERVABLES.clear()
        start = time.perf_counter()
        vnoise.heisenberg_expectations(kind, noisy_x[:1], weights, model)
        pull_back = time.perf_counter() - start
        jobs = {"noisy": (lambda: vnoise.expectations(kind, noisy_x, weights, noise=model), len(noisy_x)),
                "density": (lambda: vnoise.readout_populations(vnoise.noisy_populations(kind, noisy_x, weights, model),
                                                               model), len(noisy_x)),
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
        fused_noisy, density, fused_shots = (best[what, fastest[what]] for what in ("noisy", "density", "shots"))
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
                      "ratio": mixed / fused_noisy, "max_abs_diff": max(diffs), "pull_back_s": pull_back,
                      "density_matrix_per_sample_s": density, "density_matrix_ratio": mixed / density},
            "shots": {"shots": SHOTS, "fused_per_sample_s": fused_shots, "fused_batch": len(shots_x),
                      "fused_threads": fastest["shots"],
                      "default_qubit_per_sample_s": qubit, "default_qubit_samples": len(qubit_times),
                      "ratio": qubit / fused_shots},
        })
    met = all(r[k]["ratio"] >= TARGET for r in rows for k in ("noisy", "shots"))
    return {"rows": rows, "noise": model.spec(), "target_ratio": TARGET, "met": met, "rounds": ROUNDS}


def measure_device(name: str, heads, shots: int, seed: int) -> dict:
    """The device row: per head, the fast route and the qiskit-aer reference per sample, and the fast route's <Z>
    error against aer's exact density matrix and against the reference's shots."""
    from vkd_policy import device as vdevice

    name = vdevice.resolve(name)
    backend = vdevice.load_backend(name)
    for kind in heads:
        vdevice.check_fits(backend, kind)
    start = time.perf_counter()
    vdevice.aer_noise_model(name)  # built once (cached), not part of any per-sample time
    build = time.perf_counter() - start
    g = torch.Generator().manual_seed(seed + 17)
    rows = []
    for kind in heads:
        n = QUBITS[kind]
        weights = torch.rand(2, n, 2, generator=g, dtype=torch.float64) * 2 * math.pi
        x = _inputs(kind, DEVICE_BATCH + 1, g)
        model_x, x = x[0], x[1:]  # the effective model comes from another sample's transpile: it is reused across inputs
        start = time.perf_counter()
        model = vdevice.effective_model(vdevice.transpile_head(kind, model_x, weights, name, seed=seed))
        derive = time.perf_counter() - start
        shot_gen = torch.Generator().manual_seed(seed)
        best = {t: float("inf") for t in THREADS}
        threads = torch.get_num_threads()
        try:
            for r in range(ROUNDS):
                for t in THREADS:
                    torch.set_num_threads(t)
                    if r == 0:
                        vnoise.expectations(kind, x, weights, shots=shots, noise=model, generator=shot_gen)
                    start = time.perf_counter()
                    vnoise.expectations(kind, x, weights, shots=shots, noise=model, generator=shot_gen)
                    best[t] = min(best[t], (time.perf_counter() - start) / len(x))
        finally:
            torch.set_num_threads(threads)
        fastest = min(THREADS, key=lambda t: best[t])
        start = time.perf_counter()
        ref = vdevice.reference_expectations(kind, x[0].numpy(), weights.numpy(), name, shots=shots, seed=seed,
                                             seed_transpiler=seed)[0]
        reference = time.perf_counter() - start
        fast_exact = vnoise.expectations(kind, x[:1], weights, noise=model)[0].numpy()
        exact = vdevice.exact_reference(vdevice.transpile_head(kind, x[0].numpy(), weights.numpy(), name, seed=seed))
        ideal = vnoise.expectations(kind, x[:1], weights)[0].numpy()
        sigma = np.sqrt(np.clip(1 - fast_exact ** 2, 1e-12, None) / shots)
        rows.append({"head": kind, "qubits": n, "shots": shots, "fast_per_sample_s": best[fastest],
                     "fast_batch": len(x), "fast_threads": fastest, "reference_per_sample_s": reference,
                     "reference_samples": 1, "reference_route": vdevice.reference_route(kind),
                     "ratio": reference / best[fastest], "effective_model_s": derive,
                     "max_abs_diff_exact": float(np.abs(fast_exact - exact).max()),
                     "max_abs_diff_shots": float(np.abs(fast_exact - ref).max()),
                     "max_z_shots": float((np.abs(fast_exact - ref) / sigma).max()),
                     "noise_effect": float(np.abs(ideal - exact).max())})
    for r in rows:
        r["target_ratio"] = DEVICE_TARGET if r["head"] in DEVICE_TARGET_HEADS else None
    return {"device": name, "noise_model_build_s": build, "target_ratio": DEVICE_TARGET, "rows": rows,
            "met": all(r["ratio"] >= r["target_ratio"] for r in rows if r["target_ratio"] is not None)}


def run(args: argparse.Namespace) -> int:
    try:
        model = vnoise.NoiseModel.parse(args.noise)
    except ValueError as error:
        raise VkdError(f"--noise: {error}") from None
    if not model.gate_noise:
        raise VkdError(f"--noise {args.noise!r} has no gate noise: the density-matrix comparison needs some")
    device_name = getattr(args, "device_model", "FakeTorino")
    if device_name and device_name.lower() != "none":
        from vkd_policy import device as vdevice

        vdevice.resolve(device_name)  # an unknown name fails before the long measurement
    result = measure(args.samples, args.seed, model)
    if device_name and device_name.lower() != "none":
        result["device"] = measure_device(device_name, getattr(args, "device_heads", ["angle"]),
                                          getattr(args, "device_shots", 4096), args.seed)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"noise: {result['noise']}   (vkd_policy.noise vs PennyLane, per sample; fused: best of {result['rounds']} rounds)")
    print(f"{'head':10s} {'what':22s} {'fused':>11s} {'PennyLane':>11s} {'ratio':>9s}  target >= {TARGET:.0f}x")
    for r in result["rows"]:
        a, b = r["noisy"], r["shots"]
        print(f"{r['head']:10s} {'noisy <Z> (exact)':22s} {a['fused_per_sample_s'] * 1e3:9.2f}ms "
              f"{a['default_mixed_per_sample_s']:9.2f}s {a['ratio']:8.0f}x  {'met' if a['ratio'] >= TARGET else 'NOT met'}"
              f"  (default.mixed; max |diff| {a['max_abs_diff']:.1e}; fused on {a['fused_threads']} thread(s); "
              f"pulled back once per weights in {a['pull_back_s']:.2f}s)")
        print(f"{'':10s} {'  per-frame density m.':22s} {a['density_matrix_per_sample_s'] * 1e3:9.2f}ms "
              f"{a['default_mixed_per_sample_s']:9.2f}s {a['density_matrix_ratio']:8.0f}x  "
              f"(the path with gradients, as noise-aware training runs it)")
        print(f"{'':10s} {f'<Z> from {SHOTS} shots':22s} {b['fused_per_sample_s'] * 1e6:9.1f}us "
              f"{b['default_qubit_per_sample_s'] * 1e3:9.2f}ms {b['ratio']:8.0f}x  {'met' if b['ratio'] >= TARGET else 'NOT met'}"
              f"  (default.qubit, shots={SHOTS}; fused on {b['fused_threads']} thread(s))")
    d = result.get("device")
    if d:
        print(f"device {d['device']}: fast route (effective model, vkd_policy.noise) vs qiskit-aer (backend noise model, "
              f"built once in {d['noise_model_build_s']:.1f}s), per sample")
        for r in d["rows"]:
            if r["target_ratio"] is None:
                ok = "(no target: the issue's is for the 8-qubit circuit)"
            else:
                ok = f"{'met' if r['ratio'] >= r['target_ratio'] else 'NOT met'} (target >= {r['target_ratio']:.0f}x)"
            what = f"<Z> from {r['shots']} shots"
            print(f"{r['head']:10s} {what:22s} "
                  f"{r['fast_per_sample_s'] * 1e3:9.2f}ms {r['reference_per_sample_s']:9.2f}s {r['ratio']:8.0f}x  {ok}"
                  f" (reference: {r['reference_route']}, transpilation included)")
            print(f"{'':10s} {'<Z> error':22s} |fast - aer density matrix| {r['max_abs_diff_exact']:.4f} "
                  f"(noise moves <Z> by up to {r['noise_effect']:.3f}); |fast - aer shots| {r['max_abs_diff_shots']:.4f} "
                  f"(z {r['max_z_shots']:.1f}); effective model {r['effective_model_s']:.2f}s once")
    met = result["met"] and (not d or d["met"])
    print(f"all targets: {'met' if met else 'NOT met'}")
    return 0
