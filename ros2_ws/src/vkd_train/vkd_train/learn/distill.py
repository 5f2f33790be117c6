"""``vkd distill``: offline policy distillation of a compact head from KD bags.

Loss (Hinton/Rusu policy distillation, the paper's Eq. in Section 3):
L = T^2 * mean_i KL(softmax(z^T_i / T) || softmax(z^S_i / T)).

Every ``--eval-every`` epochs and at the end, the composed student (the teacher's frozen encoder +
the head) plays ``--eval-episodes`` greedy episodes in the pixel env (episode i seeded with
``--eval-seed`` + i, seeds the recording never used); ``best.pt`` (best evaluation) and ``final.pt``
are kept, and ``result.json`` holds selected = max(final, best), final, drift = selected - final,
every evaluation, head parameters, reduction vs D512, training time (evaluations excluded), the
time spent inside the quantum simulation (forward and backward of the circuit) and its fraction,
the dataset and teacher hashes, and the full configuration.

Defaults, and why: T = 2 (soft targets carry the teacher's preferences between actions, which
matters on CartPole where the teacher's margins are small; T = 1 learns the same but slower in
our checks), Adam with lr 1e-3 for the classical heads and the angle head's 512 -> 8 bottleneck,
and 1e-2 for a VQC's rotation angles and its read-out of <Z> (angles move on a scale of radians and
<Z> lies in [-1, 1]: 1e-3 left the amplitude head far from converged, while 1e-2 on the bottleneck
saturated pi*tanh on a teacher with large features), batch 256, 20 epochs.
Deterministic for a seed: the batch order, initialisation and evaluation all derive from it.
The angle head's bottleneck gets a data-dependent initial scale (:func:`init_angle_bottleneck`).
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from vkd_env.envs import _builtin
from vkd_env.errors import VkdError
from vkd_policy import circuit_c, count_parameters, make_head
from vkd_policy.policy import Policy, load_policy, save_head
from vkd_train.bags import dataset as ds
from vkd_train.learn.evaluation import evaluate

QUANTUM = ("angle", "amplitude")
DEFAULT_LR = {"classical": 1e-3, "quantum": 1e-2}  # linear layers / circuit rotation angles


def kd_loss(student_logits: torch.Tensor, teacher_logits: torch.Tensor, temperature: float) -> torch.Tensor:
    t = temperature
    return t * t * F.kl_div(F.log_softmax(student_logits / t, 1), F.softmax(teacher_logits / t, 1),
                            reduction="batchmean")


class CircuitTimer:
    """Wall time inside the VQC simulation: the head's forward share plus the backward pass from
    the circuit's outputs to its inputs/weights (measured with autograd hooks)."""

    def __init__(self, head):
        self.head = head
        self.backward = 0.0
        self._start = None
        self._end = None
        self._handles: list = []

    def attach(self, z: torch.Tensor, ends: list[torch.Tensor]) -> None:
        def start(grad):
            self._start = time.perf_counter()
            return grad

        def end(grad):
            self._end = time.perf_counter()
            return grad

        z.register_hook(start)
        for t in ends:
            if t.requires_grad:
                self._handles.append(t.register_hook(end))

    def settle(self) -> None:
        # a hook on a leaf (the circuit weights) stays until removed: without this, step k ran k hooks
        for handle in self._handles:
            handle.remove()
        self._handles.clear()
        if self._start is not None and self._end is not None and self._end >= self._start:
            self.backward += self._end - self._start
        self._start = self._end = None

    @property
    def total(self) -> float:
        return getattr(self.head, "quantum_seconds", 0.0) + self.backward


def _forward(head, features: torch.Tensor, timer: CircuitTimer | None) -> torch.Tensor:
    if timer is None:
        return head(features)
    inputs = head.circuit_inputs(features)
    start = time.perf_counter()
    z = head.expectations(inputs)
    head.quantum_seconds += time.perf_counter() - start
    if torch.is_grad_enabled():
        timer.attach(z, [inputs, head.weights])
    return head.readout(z)


def init_angle_bottleneck(head, features: torch.Tensor, target_std: float = 0.5) -> float:
    """Data-dependent init of the angle head's 512 -> 8 bottleneck: scale it so its outputs have
    std ``target_std`` on the training features. Teachers' feature scales differ a lot; without this a
    large-norm encoder saturates pi*tanh(z) at +-pi from the first step and the head never learns
    (seen: one of five Acrobot teachers stuck at its initial loss). Returns the factor applied."""
    with torch.no_grad():
        std = float(head.pre(features).std())
        factor = target_std / std if std > target_std else 1.0
        head.pre.weight.mul_(factor)
        head.pre.bias.mul_(factor)
    return factor


def resolve_teacher(data: ds.KDDataset, bags: list[str], teacher: str | None) -> Path:
    """The teacher the bags were recorded with (their provenance), checked by sha256."""
    from vkd_train.bags.provenance import read as bag_provenance
    from vkd_train.bags.provenance import file_sha256

    provenance = [bag_provenance(b) for b in bags]
    hashes = {p.get("teacher_sha256") for p in provenance}
    if len(hashes) != 1 or None in hashes:
        raise VkdError("the bags were recorded with different (or unnamed) teachers",
                       "distil from bags of one teacher; their encoders define the feature space")
    path = Path(teacher or provenance[0]["teacher"])
    if not path.is_absolute() and not path.is_file():
        from vkd_policy.paths import repo_root

        path = repo_root() / path
    if not path.is_file():
        raise VkdError(f"teacher {path} (named by the bag) not found", "pass --teacher PATH")
    if file_sha256(path) != hashes.pop():
        raise VkdError(f"{path} is not the teacher these bags were recorded with (sha256 differs)",
                       "pass --teacher with the checkpoint the bags name")
    return path


def distill(cfg: dict, progress: bool = True) -> dict:
    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg["seed"])
    torch.set_num_threads(cfg.get("threads", 1))
    data = ds.load(cfg["bag"], budget=cfg["budget"], seed=cfg["seed"])
    teacher_path = resolve_teacher(data, cfg["bag"], cfg.get("teacher"))
    teacher = load_policy(teacher_path, expect_head="teacher")
    # a builtin's short name, else the task's gymnasium id (LunarLander-v3)
    env_name = _builtin(teacher.metadata["env_id"]) or teacher.metadata["env_id"]
    n_actions = data.n_actions
    head = make_head(cfg["head"], n_actions, backend=cfg["backend"])
    quantum = cfg["head"] in QUANTUM
    if cfg.get("init") is not None:  # before the read-out: a device model transpiles the head's own weights
        _start_from(head, cfg["init"], cfg["head"], n_actions, teacher.metadata["encoder_sha256"])
    readout = _configure_readout(head, cfg)
    lr = cfg["lr"] if cfg["lr"] is not None else DEFAULT_LR["classical"]
    lr_circuit = cfg.get("lr_circuit") if cfg.get("lr_circuit") is not None else DEFAULT_LR["quantum"]
    if cfg.get("init") is None and cfg["head"] == "angle":
        init_angle_bottleneck(head, torch.as_tensor(data.features[:4096]))
    if quantum:  # the circuit and its read-out of <Z> in [-1, 1] at lr_circuit; the 512 -> 8 bottleneck at lr
        groups = [{"params": [head.weights, *head.readout.parameters()], "lr": lr_circuit}]
        if head.pre is not None:
            groups.append({"params": list(head.pre.parameters()), "lr": lr})
        opt = torch.optim.Adam(groups)
    else:
        opt = torch.optim.Adam(head.parameters(), lr=lr)
    timer = CircuitTimer(head) if quantum else None
    # --threads N: torch's threads; for the VQC heads' training steps on the C kernels, the kernels'
    # instead (torch then runs one: its idle OpenMP workers would spin against the kernel threads)
    threads = cfg.get("threads", 1)
    split = quantum and cfg["backend"] == "fused" and threads > 1 and circuit_c.library() is not None

    def training_threads(training: bool) -> None:
        torch.set_num_threads(1 if training and split else threads)
        circuit_c.THREADS = threads if training and split else 1

    features = torch.as_tensor(data.features)
    targets = torch.as_tensor(data.logits)
    gen = torch.Generator().manual_seed(cfg["seed"])
    evals, best = [], None
    policy = Policy(teacher.encoder, head, {**teacher.metadata, "head": cfg["head"]})

    def evaluate_now(epoch: int) -> dict:
        training_threads(False)
        head.eval()
        t0, q0 = time.perf_counter(), getattr(head, "quantum_seconds", 0.0)
        r = evaluate(policy.act, env_name, cfg["eval_episodes"], cfg["eval_seed"])
        if quantum:
            head.quantum_seconds = q0  # evaluation is not training time
        head.train()
        return {"epoch": epoch, "mean": r["mean"], "std": r["std"], "returns": r["returns"],
                "seconds": time.perf_counter() - t0}

    def save(name: str) -> None:  # the teacher named relative to the checkout when inside it (a clone elsewhere loads it)
        save_head(out / name, cfg["head"], head, n_actions, teacher.metadata["env_id"],
                  teacher.metadata["encoder_sha256"], _portable(teacher_path), cfg, observation=teacher.contract.to_dict())

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg["epochs"], desc=f"distill {cfg['head']}", unit="epoch")
    train_seconds, losses = 0.0, []
    head.train()
    for epoch in range(1, cfg["epochs"] + 1):
        training_threads(True)
        t0 = time.perf_counter()
        order = torch.randperm(len(features), generator=gen)
        total = 0.0
        for i in range(0, len(order), cfg["batch_size"]):
            idx = order[i:i + cfg["batch_size"]]
            loss = kd_loss(_forward(head, features[idx], timer), targets[idx], cfg["temperature"])
            opt.zero_grad()
            loss.backward()
            if timer is not None:
                timer.settle()
            opt.step()
            if not math.isfinite(loss.item()):
                raise VkdError(f"the {cfg['head']} head's distillation loss became {loss.item()} in epoch {epoch}",
                               "lower --lr / --lr-circuit, or check the bag (vkd bag info)")
            total += loss.item() * len(idx)
        train_seconds += time.perf_counter() - t0
        losses.append(total / len(order))
        if epoch % cfg["eval_every"] == 0 or epoch == cfg["epochs"]:
            e = evaluate_now(epoch)
            evals.append(e)
            if best is None or e["mean"] > best["mean"]:
                best = e
                save("best.pt")
        if bar is not None:
            bar.set_postfix(loss=f"{losses[-1]:.4f}", ret=f"{evals[-1]['mean']:.1f}" if evals else "-")
            bar.update(1)
    if bar is not None:
        bar.close()
    training_threads(False)
    save("final.pt")
    final = evals[-1]
    selected = max(final["mean"], best["mean"])
    params = count_parameters(head)
    d512 = count_parameters(make_head("d512", n_actions))
    quantum_s = timer.total if timer is not None else 0.0
    result = {
        "env": env_name, "head": cfg["head"], "backend": cfg["backend"] if quantum else None,
        "selected": selected, "final": final["mean"], "final_std": final["std"], "best": best["mean"],
        "best_epoch": best["epoch"], "drift": selected - final["mean"], "evaluations": evals,
        "head_parameters": params, "reduction_vs_d512": 100.0 * (1 - params / d512),
        "train_seconds": train_seconds, "quantum_seconds": quantum_s,
        "quantum_fraction": quantum_s / train_seconds if train_seconds else 0.0,
        "eval_seconds": sum(e["seconds"] for e in evals), "losses": losses,
        "dataset": {"steps": len(data), "episodes": data.n_episodes, "sha256": data.sha256(), "bags": data.sources},
        "teacher": {"path": str(teacher_path), "encoder_sha256": teacher.metadata["encoder_sha256"]},
        "config": {**cfg, "lr": lr, "lr_circuit": lr_circuit if quantum else None}, "readout": readout,
    }
    tmp = out / "result.json.tmp"
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(out / "result.json")
    return result


def _init_checkpoint(path, kind: str):
    """``--init``'s checkpoint, loaded and checked to hold a ``kind`` head (before any bag is read)."""
    from vkd_policy import checkpoint

    if not str(path).strip():
        raise VkdError("--init is empty", "pass a head checkpoint written by `vkd distill` (or leave --init out)")
    if Path(path).is_dir():
        raise VkdError(f"--init {path} is a folder", f"pass the checkpoint inside it, e.g. {Path(path) / 'best.pt'}")
    ckpt = checkpoint.load(path)  # a missing or malformed file is a VkdError naming it
    found = ckpt.metadata["head"]
    if found != kind:
        article = "an" if kind[0] in "aeiou" else "a"
        raise VkdError(f"--init {path} holds a {found!r} head, not {kind!r}", f"pass {article} {kind} head checkpoint")
    return ckpt


def _start_from(head, path, kind: str, n_actions: int, encoder_sha256: str) -> None:
    """``--init``: the head's weights from a head checkpoint of the same kind, task and teacher encoder."""
    ckpt = _init_checkpoint(path, kind)
    meta = ckpt.metadata
    if int(meta["n_actions"]) != n_actions:
        raise VkdError(f"--init {path} has {meta['n_actions']} actions, the bags' task {n_actions}",
                       "pass a head distilled for this task")
    if meta.get("encoder_sha256") != encoder_sha256:
        raise VkdError(f"--init {path} was distilled on another teacher's encoder", "pass a head of the bags' teacher")
    try:
        head.load_state_dict(ckpt.head)
    except RuntimeError as error:
        raise VkdError(f"--init {path} does not fit a {kind} head: {' '.join(str(error).split())[:500]}",
                       "pass a checkpoint written by `vkd distill`") from None


def _readout(cfg: dict) -> tuple[int, str, str] | None:
    """The config's read-out (shots, noise, device_model), checked; None when none is set. A bad value, or one
    set for a classical head, is a VkdError."""
    from vkd_policy.readout import check_readout

    shots, noise, device_model = int(cfg.get("shots") or 0), str(cfg.get("noise") or ""), str(cfg.get("device_model") or "")
    check_readout(shots, noise, device_model)
    if not (shots or noise.strip() or device_model.strip()):
        return None
    if cfg["head"] not in QUANTUM:
        raise VkdError(f"--shots/--noise/--device-model are a VQC head's read-out; {cfg['head']} is classical",
                       "distil an angle or amplitude head with them, or leave them out")
    return shots, noise, device_model


def _configure_readout(head, cfg: dict) -> str:
    """Noise-aware distillation: the VQC head trains and is evaluated with this read-out (shots drawn from a
    generator seeded ``seed``); "exact" when none is set."""
    from vkd_policy.readout import configure_readout

    readout = _readout(cfg)
    return "exact" if readout is None else configure_readout(head, *readout, cfg["seed"])


def config_from_args(args: argparse.Namespace) -> dict:
    return {"bag": [str(b) for b in args.bag], "head": args.head, "budget": args.budget, "temperature": args.temperature,
            "epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr, "lr_circuit": args.lr_circuit,
            "seed": args.seed,
            "eval_every": args.eval_every, "eval_episodes": args.eval_episodes, "eval_seed": args.eval_seed,
            "backend": args.backend, "out": str(args.out), "teacher": args.teacher, "threads": args.threads,
            "shots": args.shots, "noise": args.noise, "device_model": args.device_model,
            "init": None if args.init is None else str(args.init)}


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if Path(cfg["out"]).exists() and not Path(cfg["out"]).is_dir():
        raise VkdError(f"--out {cfg['out']} is a file; distill writes a folder (best.pt, final.pt, result.json)",
                       "choose a folder for --out")
    if (Path(cfg["out"]) / "result.json").exists() and not args.force:
        raise VkdError(f"{cfg['out']} already holds a result.json", "choose another --out, or pass --force")
    if cfg["epochs"] < 1 or cfg["eval_every"] < 1 or cfg["batch_size"] < 1 or cfg["eval_episodes"] < 1:
        raise VkdError("--epochs, --eval-every, --batch-size and --eval-episodes must be positive")
    if cfg["temperature"] <= 0 or not math.isfinite(cfg["temperature"]):
        raise VkdError(f"--temperature must be positive, got {cfg['temperature']}")
    _readout(cfg)  # a bad read-out, or one for a classical head: refused before the bag is read
    if cfg["init"] is not None:
        from vkd_train.bags.provenance import file_sha256

        _init_checkpoint(cfg["init"], cfg["head"])  # so is a bad --init
        cfg["init_sha256"] = file_sha256(cfg["init"])
    r = distill(cfg)
    print(f"{r['head']} on {r['env']}: selected {r['selected']:.1f} (final {r['final']:.1f}, best {r['best']:.1f} at "
          f"epoch {r['best_epoch']}, drift {r['drift']:.1f}); {r['head_parameters']} head parameters "
          f"({r['reduction_vs_d512']:.1f}% fewer than D512); training {r['train_seconds']:.1f} s"
          + (f", {100 * r['quantum_fraction']:.1f}% in the circuit simulation" if r["quantum_seconds"] else "")
          + (f"; trained and evaluated with read-out: {r['readout']}" if r["readout"] != "exact" else "")
          + f"; wrote {cfg['out']}/result.json")
    return 0


def _portable(path) -> str:
    """``path`` relative to the vkd checkout if it lies inside it, else absolute."""
    from vkd_policy.paths import repo_root

    path = Path(path).resolve()
    try:
        return str(path.relative_to(repo_root()))
    except ValueError:
        return str(path)
