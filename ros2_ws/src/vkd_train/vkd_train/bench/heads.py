"""``vkd bench heads``: every head on every backend, side by side in one run.

Per head and backend: the time of one training step's forward + backward on a batch of 256
(the KD loss against random teacher logits) and the inference latency at batch 1. PennyLane's
simulators are slow on the big circuits, so they run a smaller batch where noted and the
comparison is per sample (``batch`` says what ran). Ratios: fused against lightning.qubit per
training sample (targets: >= 300x angle, >= 1000x amplitude) and the fused VQC training step
against Classical D8's (target: within 3x). The classical and fused heads are timed in interleaved
rounds (``ROUNDS`` x ``STEPS`` steps), each keeping its best round.

Every head gets the same ``CORES`` (2) and runs in its best way of using them, measured side by
side: the classical heads with torch on 1 or 2 threads, the fused VQC heads also with torch on one
thread and the C circuit kernels on two (torch's idle OpenMP workers spin and slow kernel threads
down, so the two are not mixed). Each row says which configuration was fastest (``threads``).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
import torch.nn.functional as F

from vkd_policy import circuit_c
from vkd_policy.heads import make_head

BATCH = 256
# batch sizes the PennyLane backends run (time per sample is what is compared)
SLOW_BATCH = {("angle", "lightning.qubit"): 64, ("amplitude", "lightning.qubit"): 8,
              ("angle", "default.qubit"): 256, ("amplitude", "default.qubit"): 32}
TARGETS = {"angle": 300.0, "amplitude": 1000.0}
CORES = 2
# (torch threads, C kernel threads) tried per head
CONFIGS = {"classical": [(1, 1), (CORES, 1)], "fused": [(1, 1), (CORES, 1), (1, CORES)]}


def _time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _setup(name: str, backend: str, n_actions: int, seed: int, quick: bool):
    """(train_step, infer, batch) closures for one head on one backend."""
    torch.manual_seed(seed)
    head = make_head(name, n_actions, backend=backend if name in ("angle", "amplitude") else "fused")
    batch = SLOW_BATCH.get((name, backend), BATCH)
    if quick:
        batch = min(batch, 8) if backend != "fused" else batch
    features = torch.relu(torch.randn(batch, 512))
    teacher = torch.randn(batch, n_actions)

    def train_step():
        head.zero_grad()
        loss = F.kl_div(F.log_softmax(head(features), 1), F.softmax(teacher, 1), reduction="batchmean")
        loss.backward()

    one = features[:1]

    def infer():
        with torch.no_grad():
            head(one)

    return train_step, infer, batch


def _row(name: str, backend: str, batch: int, step: float, latency: float, threads: tuple[int, int] | None) -> dict:
    row = {"head": name, "backend": backend, "batch": batch, "train_step_s": step,
           "train_per_sample_s": step / batch, "train_step_256_s": step / batch * BATCH, "infer_batch1_ms": 1000 * latency}
    if threads is not None:
        row["threads"] = {"torch": threads[0], "kernel": threads[1]}
    return row


def _use(threads: tuple[int, int]) -> None:
    torch.set_num_threads(threads[0])
    circuit_c.THREADS = threads[1]


# The fast heads (classical, fused) are timed in interleaved rounds and each keeps its best round's
# median: this machine's speed drifts by tens of percent within a minute, and a ratio of two
# timings taken a minute apart measured the drift as much as the heads.
ROUNDS, STEPS = 5, 20


def measure(seed: int = 0, quick: bool = False, n_actions: int = 2) -> dict:
    kernel_threads = circuit_c.THREADS
    fast = [(name, "torch") for name in ("d512", "d16", "d8")] + [(name, "fused") for name in ("angle", "amplitude")]
    slow = [(name, b) for name in ("angle", "amplitude") for b in ("default.qubit", "lightning.qubit")]
    setups = {key: _setup(*key, n_actions, seed, quick) for key in fast}
    configs = {key: CONFIGS["fused" if key[1] == "fused" else "classical"] for key in fast}
    best = {(key, c): (float("inf"), float("inf")) for key in fast for c in configs[key]}
    rounds = 2 if quick else ROUNDS
    try:
        for _ in range(rounds):
            for key, (train_step, infer, _batch) in setups.items():
                for c in configs[key]:
                    _use(c)
                    step, latency = _time(train_step, STEPS), _time(infer, 10 * STEPS)
                    best[key, c] = (min(best[key, c][0], step), min(best[key, c][1], latency))
        rows = []
        for key in fast:  # each head in its fastest configuration (training step; latency: its best too)
            c = min(configs[key], key=lambda c: best[key, c][0])
            rows.append(_row(*key, setups[key][2], best[key, c][0], min(best[key, d][1] for d in configs[key]), c))
        _use((CORES, 1))
        for key in slow:
            train_step, infer, batch = _setup(*key, n_actions, seed, quick)
            rows.append(_row(*key, batch, _time(train_step, 1), _time(infer, 3), None))
    finally:
        circuit_c.THREADS = kernel_threads
    by = {(r["head"], r["backend"]): r for r in rows}
    d8 = by[("d8", "torch")]["train_step_256_s"]
    ratios = {}
    for name in ("angle", "amplitude"):
        fused = by[(name, "fused")]
        ratios[f"{name}_fused_vs_lightning"] = by[(name, "lightning.qubit")]["train_per_sample_s"] / fused["train_per_sample_s"]
        ratios[f"{name}_fused_vs_default_qubit"] = by[(name, "default.qubit")]["train_per_sample_s"] / fused["train_per_sample_s"]
        ratios[f"{name}_fused_step_over_d8_step"] = fused["train_step_256_s"] / d8
    return {"rows": rows, "ratios": ratios, "cores": CORES, "rounds": rounds}


def run(args: argparse.Namespace) -> int:
    result = measure(args.seed, args.quick)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{'head':10s} {'backend':16s} {'batch':>5s} {'train step (256)':>17s} {'per sample':>11s} {'infer b=1':>10s}"
          f"  fastest on {result['cores']} cores")
    for r in result["rows"]:
        t = r.get("threads")
        how = "" if t is None else f"  torch {t['torch']} thread(s)" + (f", kernels {t['kernel']}" if r["backend"] == "fused" else "")
        print(f"{r['head']:10s} {r['backend']:16s} {r['batch']:5d} {r['train_step_256_s'] * 1000:15.2f}ms "
              f"{r['train_per_sample_s'] * 1e6:9.1f}us {r['infer_batch1_ms']:8.3f}ms{how}")
    q = result["ratios"]
    for name in ("angle", "amplitude"):
        speed = q[f"{name}_fused_vs_lightning"]
        within = q[f"{name}_fused_step_over_d8_step"]
        print(f"{name}: fused is {speed:,.0f}x lightning.qubit per training sample (target >= {TARGETS[name]:.0f}x: "
              f"{'met' if speed >= TARGETS[name] else 'NOT met'}), {q[f'{name}_fused_vs_default_qubit']:,.0f}x default.qubit; "
              f"fused step = {within:.2f}x the Classical D8 step (target <= 3x: {'met' if within <= 3 else 'NOT met'})")
    return 0
