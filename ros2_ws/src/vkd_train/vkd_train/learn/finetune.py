"""``vkd finetune``: on-policy PPO of a student, starting from a distilled head (the warm start).

The paper's conclusion proposes using the distilled head "as a warm start for partially end-to-end
or on-policy hybrid training". This module is that step, read top to bottom like a CleanRL script:

* **actor**: the teacher's frozen encoder f_T followed by the head (any of the five; a VQC head runs
  on the fused simulator, whose gradients are exact). ``--unfreeze-last`` also trains f_T's last
  linear layer (3136 -> 512, "partially end-to-end"); the convolutions stay frozen.
* **critic**: a small MLP (512 -> 64 -> 64 -> 1, tanh) on the frozen encoder's features.
* **rollouts**: ``n_envs`` slots of :func:`vkd_env.vector.make_batch` (a builtin env's batched fast
  renderer, or any gymnasium pixel env), actions sampled from
  softmax(logits). The frozen part of the encoder runs **once per rollout sample**, when the sample is
  collected; PPO's epochs reuse the cached tensors (features, or the 3136 conv features with
  ``--unfreeze-last``), never the encoder (tested with a hook on the convolutions).
* **update**: PPO's clipped objective with GAE(lambda), advantages normalised per minibatch, a time-limit
  truncation bootstrapped with the critic's value of the last observation, gradient-norm clipping.
  The first ``critic_warmup`` updates train only the critic, so a random critic's advantages cannot
  undo the warm start before it has learnt anything.
* **chunks**: ``chunk`` updates form a chunk. Every chunk starts fresh episodes whose seeds follow
  from (seed, chunk), and after every chunk the whole state (weights, optimiser, random stream, the
  curve) is saved to ``OUT/work/``. A rerun of the same command resumes after the last saved chunk
  and gives exactly the numbers an uninterrupted run gives (tested); a work folder of another
  configuration is refused.
* **curve**: greedy evaluation over ``eval_episodes`` seeded episodes before the first update and
  after every chunk; the run's ``steps_to_threshold`` is the first env-step count whose evaluation
  reaches the env's solved threshold. The end is evaluated over ``final_episodes``.

Why not stable-baselines3's PPO here (the teachers use it): its policies recompute the features
extractor on every minibatch of every epoch, and its resume does not restore the random stream or
the rollout; both matter for this experiment (speed, and curves that can be compared).

Writes ``OUT/final.pt`` (a head checkpoint composed with its teacher, or, with ``--unfreeze-last``, one
carrying its own encoder; ``head_node`` serves both), ``OUT/best.pt`` (the best curve point) and
``OUT/result.json`` (curve, timings, hashes, configuration).
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vkd_env.envs import spec
from vkd_env.errors import VkdError
from vkd_env.vector import make_batch
from vkd_policy import checkpoint
from vkd_policy.encoder import FEATURES, NatureCNN, state_sha256
from vkd_policy.heads import HEAD_NAMES, make_head
from vkd_policy.policy import Policy, load_policy
from vkd_train.learn.evaluation import evaluate

QUANTUM = ("angle", "amplitude")
DEFAULTS = {
    "n_envs": 8, "n_steps": 128, "epochs": 4, "minibatch": 256, "gamma": 0.99, "gae_lambda": 0.95, "clip": 0.2,
    "ent_coef": 0.0, "vf_coef": 0.5, "max_grad_norm": 0.5, "lr": 3e-4, "lr_circuit": 3e-3, "lr_critic": 1e-3,
    "critic_warmup": 2, "chunk": 5, "eval_episodes": 20, "final_episodes": 100, "eval_seed": 1_000_000,
    "unfreeze_last": False, "threads": 1,
}
#: the keys a resume may change: only how far the run goes
GROWABLE = ("steps", "final_episodes")


class Critic(nn.Module):
    """V(s) from the frozen encoder's 512 features."""

    def __init__(self, width: int = 64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(FEATURES, width), nn.Tanh(), nn.Linear(width, width), nn.Tanh(),
                                 nn.Linear(width, 1))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features).squeeze(-1)


class Actor(nn.Module):
    """The head, behind the encoder's last linear layer when that layer is trained too.

    Its input is what the rollout cached: the frozen features, or (``last`` given) the frozen
    convolutions' 3136 outputs."""

    def __init__(self, head: nn.Module, last: nn.Linear | None = None):
        super().__init__()
        self.head = head
        self.last = last

    def forward(self, cached: torch.Tensor) -> torch.Tensor:
        features = torch.relu(self.last(cached)) if self.last is not None else cached
        return self.head(features)


class Frozen:
    """The frozen encoder split where the actor's input starts: ``conv(obs)`` then ``linear``."""

    def __init__(self, encoder: NatureCNN):
        self.encoder = encoder

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 [B, 4, 84, 84] -> (conv features [B, 3136], features [B, 512]), both frozen."""
        conv = self.encoder.cnn(self.encoder.scale(torch.as_tensor(obs)))
        return conv, self.encoder.linear(conv)


def load_student(cfg: dict) -> tuple[Policy, str | None]:
    """The warm start (a ``vkd distill`` checkpoint composed with its teacher) or, with
    ``random_head``, a freshly initialised head on the teacher's encoder. Refuses another env's
    checkpoint and a teacher whose encoder is not the head's, before any step."""
    env_id = spec(cfg["env"]).id
    if cfg.get("student"):
        policy = load_policy(cfg["student"], teacher=cfg.get("teacher"), backend="fused")
        if policy.metadata["head"] == "teacher":
            raise VkdError(f"{cfg['student']} is a teacher checkpoint, not a distilled head",
                           "pass a `vkd distill` checkpoint (OUT/best.pt or final.pt), or --random-head HEAD --teacher T")
        source = cfg["student"]
    else:
        if not cfg.get("teacher"):
            raise VkdError("--random-head needs --teacher", "pass the teacher whose frozen encoder the head sits on")
        teacher = load_policy(cfg["teacher"], expect_head="teacher")
        torch.manual_seed(cfg["seed"])  # the fresh head's weights follow --seed
        head = make_head(cfg["random_head"], teacher.n_actions, backend="fused")
        policy = Policy(teacher.encoder, head, {**teacher.metadata, "head": cfg["random_head"], "teacher": cfg["teacher"]})
        source = None
    if policy.metadata["env_id"] != env_id:
        raise VkdError(f"{cfg.get('student') or cfg['teacher']} is for {policy.metadata['env_id']}, not {env_id} (--env {cfg['env']})",
                       f"pass --env for the checkpoint's task, or a checkpoint distilled for {cfg['env']}")
    return policy, source


def optimiser(actor: Actor, critic: Critic, cfg: dict) -> torch.optim.Adam:
    """Adam with the distillation's split: a VQC's rotation angles and read-out at ``lr_circuit``,
    every classical layer of the actor at ``lr``, the critic at ``lr_critic``."""
    head = actor.head
    if cfg["head"] in QUANTUM:
        circuit = [head.weights, *head.readout.parameters()]
        ids = {id(p) for p in circuit}
        groups = [{"params": circuit, "lr": cfg["lr_circuit"]}]
        rest = [p for p in actor.parameters() if id(p) not in ids]
    else:
        groups, rest = [], list(actor.parameters())
    if rest:
        groups.append({"params": rest, "lr": cfg["lr"]})
    groups.append({"params": list(critic.parameters()), "lr": cfg["lr_critic"]})
    return torch.optim.Adam(groups)


def chunk_seeds(seed: int, chunk: int):
    """The episode seeds of one chunk, an endless stream fixed by (seed, chunk)."""
    rng = np.random.default_rng([seed, chunk])
    while True:
        yield int(rng.integers(0, 2**31 - 1))



class Slots:
    """The rollout's running state within a chunk: the envs, their current observations (already
    encoded), each slot's return so far, and the chunk's episode seeds."""

    def __init__(self, env: str, frozen: Frozen, cfg: dict, chunk: int):
        self.batch = make_batch(env, cfg["n_envs"])
        self.frozen = frozen
        self.seeds = chunk_seeds(cfg["seed"], chunk)
        self.batch.reset(range(self.batch.n), [next(self.seeds) for _ in range(self.batch.n)])
        self.conv, self.feat = frozen(self.batch.obs)
        self.ret = np.zeros(self.batch.n)
        self.finished: list[float] = []  # returns of the episodes that ended in this chunk


def rollout(s: Slots, actor: Actor, critic: Critic, cfg: dict, gen: torch.Generator,
            keep_frames: bool = False) -> dict[str, torch.Tensor]:
    """``n_steps`` steps of every slot. Each observation goes through the frozen encoder once, when it
    arrives (the last observation of a time-limited episode too: its value bootstraps the reward)."""
    n = s.batch.n
    keep = {k: [] for k in ("x", "feat", "action", "logp", "value", "reward", "done")}
    for _ in range(cfg["n_steps"]):
        x = s.conv if cfg["unfreeze_last"] else s.feat
        with torch.no_grad():
            logits = actor(x).float()
            value = critic(s.feat)
        action = torch.multinomial(F.softmax(logits, dim=1), 1, generator=gen).squeeze(1)
        logp = F.log_softmax(logits, dim=1).gather(1, action[:, None]).squeeze(1)
        obs_before = s.batch.obs.copy() if keep_frames else None
        _, reward, term, trunc = s.batch.step(range(n), action.numpy())
        s.ret += reward
        reward = torch.as_tensor(reward, dtype=torch.float32)
        done = term | trunc
        cut = np.flatnonzero(trunc & ~term)
        if len(cut):  # a time limit is not a failure: bootstrap with the value of the last observation
            with torch.no_grad():
                reward[cut] += cfg["gamma"] * critic(s.frozen(s.batch.obs[cut])[1])
        if done.any():
            slots = np.flatnonzero(done)
            s.finished.extend(float(r) for r in s.ret[slots])
            s.ret[slots] = 0.0
            s.batch.reset(slots, [next(s.seeds) for _ in slots])
        if keep_frames:  # benchmark only: the frames, for an update that encodes them again
            keep.setdefault("frames", []).append(torch.as_tensor(obs_before))
        for key, value_ in (("x", x), ("feat", s.feat), ("action", action), ("logp", logp), ("value", value),
                            ("reward", reward), ("done", torch.as_tensor(done, dtype=torch.float32))):
            keep[key].append(value_)
        s.conv, s.feat = s.frozen(s.batch.obs)  # every slot's next observation, encoded once
    with torch.no_grad():
        last_value = critic(s.feat)
    out = {k: torch.stack(v) for k, v in keep.items()}
    out["advantage"], out["return"] = gae(out["reward"], out["value"], out["done"], last_value, cfg["gamma"], cfg["gae_lambda"])
    return out


def gae(reward, value, done, last_value, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a [T, N] rollout; ``done[t]`` ends the episode after step t."""
    advantage = torch.zeros_like(reward)
    running = torch.zeros_like(last_value)
    for t in reversed(range(reward.shape[0])):
        next_value = last_value if t == reward.shape[0] - 1 else value[t + 1]
        live = 1.0 - done[t]
        delta = reward[t] + gamma * next_value * live - value[t]
        running = delta + gamma * lam * live * running
        advantage[t] = running
    return advantage, advantage + value


def update(data: dict, actor: Actor, critic: Critic, opt: torch.optim.Optimizer, cfg: dict, gen: torch.Generator,
           actor_too: bool, recompute: Frozen | None = None) -> dict:
    """PPO epochs over the rollout's cached tensors: the encoder is not called here.

    ``recompute`` (benchmark only): encode each minibatch's frames again instead, as a policy with a
    features extractor does; what ``vkd bench finetune`` compares the cached route with."""
    flat = {k: v.reshape(-1, *v.shape[2:]) for k, v in data.items()}
    size = flat["action"].shape[0]
    stats = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "clip_fraction": 0.0}
    count = 0
    for _ in range(cfg["epochs"]):
        order = torch.randperm(size, generator=gen)
        for i in range(0, size, cfg["minibatch"]):
            idx = order[i:i + cfg["minibatch"]]
            if recompute is not None:
                conv, feat = recompute(flat["frames"][idx].numpy())
                flat["x"][idx], flat["feat"][idx] = (conv if cfg["unfreeze_last"] else feat), feat
            value_loss = 0.5 * (critic(flat["feat"][idx]) - flat["return"][idx]).pow(2).mean()
            loss = cfg["vf_coef"] * value_loss
            if actor_too:
                logits = actor(flat["x"][idx]).float()
                logp_all = F.log_softmax(logits, dim=1)
                logp = logp_all.gather(1, flat["action"][idx, None]).squeeze(1)
                entropy = -(logp_all.exp() * logp_all).sum(1).mean()
                adv = flat["advantage"][idx]
                adv = (adv - adv.mean()) / (adv.std() + 1e-8) if len(idx) > 1 else adv * 0.0
                ratio = (logp - flat["logp"][idx]).exp()
                policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - cfg["clip"], 1 + cfg["clip"])).mean()
                loss = loss + policy_loss - cfg["ent_coef"] * entropy
                stats["policy_loss"] += policy_loss.item()
                stats["entropy"] += entropy.item()
                stats["clip_fraction"] += ((ratio - 1).abs() > cfg["clip"]).float().mean().item()
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], cfg["max_grad_norm"])
            opt.step()
            if not math.isfinite(loss.item()):
                raise VkdError(f"the PPO loss became {loss.item()}", "lower --lr / --lr-circuit / --lr-critic")
            stats["value_loss"] += value_loss.item()
            count += 1
    return {k: v / max(count, 1) for k, v in stats.items()}


def greedy(frozen: Frozen, actor: Actor, unfreeze_last: bool):
    def act(obs: np.ndarray) -> np.ndarray:
        conv, feat = frozen(obs)
        with torch.no_grad():
            return actor(conv if unfreeze_last else feat).float().argmax(1).numpy()

    return act


# ------------------------------------------------------------------------------------------ the run
def _config(args: argparse.Namespace) -> dict:
    cfg = {**DEFAULTS, **{k: v for k, v in vars(args).items() if k in DEFAULTS and v is not None}}
    cfg.update(env=args.env, seed=args.seed, steps=args.steps, student=args.student, random_head=args.random_head,
               teacher=args.teacher)
    return cfg


def _identity(cfg: dict, policy: Policy, student_path: str | None) -> dict:
    """What a work folder must match to be resumed: the configuration and the exact starting weights."""
    from vkd_train.bags.provenance import file_sha256

    same = {k: v for k, v in cfg.items() if k not in GROWABLE and k not in ("student", "teacher", "out")}
    same["student_sha256"] = file_sha256(Path(student_path)) if student_path else None
    same["encoder_sha256"] = policy.metadata["encoder_sha256"]
    return same


def save_checkpoint(path: Path, actor: Actor, encoder: NatureCNN, policy: Policy, cfg: dict, extra: dict) -> Path:
    """A checkpoint ``head_node`` and ``load_policy`` take: the head alone (composed with its teacher at
    load time), or with ``--unfreeze-last`` the head with the whole encoder it now needs."""
    meta = {"head": cfg["head"], "n_actions": policy.n_actions, "env_id": policy.metadata["env_id"],
            "teacher": policy.metadata.get("teacher", ""), "preprocess": encoder.preprocess,
            "observation": policy.contract.to_dict(), "config": {**cfg, **extra}}
    own = "teacher_encoder_sha256" in policy.metadata  # the student came with its own (tuned) encoder
    if not cfg["unfreeze_last"] and not own:
        meta["encoder_sha256"] = policy.metadata["encoder_sha256"]
        return checkpoint.save(path, meta, actor.head.state_dict())
    tuned = NatureCNN(preprocess=encoder.preprocess)
    tuned.load_state_dict(encoder.state_dict())
    if actor.last is not None:
        tuned.linear[0].load_state_dict(actor.last.state_dict())
    meta["teacher_encoder_sha256"] = policy.metadata.get("teacher_encoder_sha256", policy.metadata["encoder_sha256"])
    return checkpoint.save(path, meta, actor.head.state_dict(), tuned.state_dict())


def _load_chunk(path: Path, actor: Actor, critic: Critic, opt, gen: torch.Generator) -> dict:
    """Restore a saved chunk; a damaged or foreign file is refused by name (never a raw traceback)."""
    from vkd_policy.checkpoint import _check_zip

    fix = f"remove {path} (the run resumes from the chunk before it) or the whole work folder"
    try:
        _check_zip(path)  # structure and CRCs: a truncated or bit-flipped file is named as such
    except VkdError as error:
        raise VkdError(f"saved chunk {path} is damaged: {error.problem}", fix) from None
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        actor.load_state_dict(blob["actor"])
        critic.load_state_dict(blob["critic"])
        opt.load_state_dict(blob["opt"])
        gen.set_state(blob["gen"])
        state = json.loads(blob["state"])
        if not isinstance(state, dict) or not isinstance(state.get("chunk"), int):
            raise ValueError("no chunk count")
        return state
    except Exception as error:  # noqa: BLE001 - any unreadable chunk is the user's to remove
        raise VkdError(f"saved chunk {path} cannot be resumed ({type(error).__name__}: {str(error)[:200]})", fix) from None


def finetune(cfg: dict, progress: bool = True, recompute_features: bool = False) -> dict:
    """Run (or resume) one fine-tuning; returns the result written to ``OUT/result.json``.

    ``recompute_features`` (benchmark only): PPO's epochs call the encoder again on every minibatch,
    as a features-extractor policy does; the numbers are the same, only slower."""
    out = Path(cfg["out"])
    torch.set_num_threads(cfg["threads"])
    policy, student_path = load_student(cfg)
    cfg["head"] = policy.metadata["head"]
    if cfg["head"] not in HEAD_NAMES:
        raise VkdError(f"cannot fine-tune a {cfg['head']!r} head", f"use one of {', '.join(HEAD_NAMES)}")
    work = out / "work"
    identity = _identity(cfg, policy, student_path)
    saved = work / "config.json"
    if not saved.is_file() and list(work.glob("chunk*.pt")):
        raise VkdError(f"{work} holds saved chunks but no config.json: which run they belong to is unknown",
                       f"remove {work} to start over")
    if saved.is_file():
        try:
            before = json.loads(saved.read_text())
        except ValueError as error:
            raise VkdError(f"{saved} is not valid JSON ({error})", f"remove {work} to start over") from None
        if not isinstance(before, dict):
            raise VkdError(f"{saved} is not a vkd finetune configuration", f"remove {work} to start over")
        if before != identity:
            diff = sorted(k for k in set(before) | set(identity) if before.get(k) != identity.get(k))
            raise VkdError(f"{work} holds a fine-tuning with another configuration (differs in {', '.join(diff)})",
                           f"rerun with the same arguments to resume (only --steps may grow), or remove {work} to start over")
    work.mkdir(parents=True, exist_ok=True)
    saved.write_text(json.dumps(identity, indent=1))

    torch.manual_seed(cfg["seed"])
    encoder = policy.encoder
    frozen = Frozen(encoder)
    head = policy.head.train()
    last = None
    if cfg["unfreeze_last"]:
        last = nn.Linear(3136, FEATURES)
        last.load_state_dict(encoder.linear[0].state_dict())
    actor, critic = Actor(head, last), Critic()
    opt = optimiser(actor, critic, cfg)
    gen = torch.Generator().manual_seed(cfg["seed"])
    per_update = cfg["n_envs"] * cfg["n_steps"]
    chunks = max(1, math.ceil(cfg["steps"] / (per_update * cfg["chunk"])))  # whole chunks
    updates = chunks * cfg["chunk"]
    state = {"chunk": 0, "env_steps": 0, "curve": [], "train_returns": [], "wall_s": 0.0, "stats": []}

    def evaluate_now() -> dict:
        head.eval()
        r = evaluate(greedy(frozen, actor, cfg["unfreeze_last"]), cfg["env"], cfg["eval_episodes"], cfg["eval_seed"])
        head.train()
        return {"env_steps": state["env_steps"], "mean": r["mean"], "std": r["std"]}

    done = sorted((p for p in work.glob("chunk*.pt") if p.stem[5:].isdigit()), key=lambda p: int(p.stem[5:]))
    resumed_from = 0
    if done:
        state = _load_chunk(done[-1], actor, critic, opt, gen)
        resumed_from = state["chunk"]
        if state["chunk"] > chunks:
            raise VkdError(f"{work} already holds {state['chunk']} chunks ({state['env_steps']} env steps), more than "
                           f"--steps {cfg['steps']} asks for", "pass at least the --steps of the saved run (it may only grow)")
        if progress:
            print(f"[finetune] resuming after chunk {state['chunk']} ({state['env_steps']} env steps) from {work}")
    else:
        state["curve"].append(evaluate_now())
        save_checkpoint(out / "best.pt", actor, encoder, policy, cfg, {"env_steps": 0})  # the start, until beaten
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=updates * per_update, initial=min(state["env_steps"], updates * per_update), unit="step",
                   desc=f"finetune {cfg['head']}", mininterval=1.0)
    while state["chunk"] < chunks:
        c = state["chunk"]
        t0 = time.perf_counter()
        slots = Slots(cfg["env"], frozen, cfg, c)
        for u in range(c * cfg["chunk"], (c + 1) * cfg["chunk"]):
            data = rollout(slots, actor, critic, cfg, gen, keep_frames=recompute_features)
            stats = update(data, actor, critic, opt, cfg, gen, actor_too=u >= cfg["critic_warmup"],
                           recompute=frozen if recompute_features else None)
            state["env_steps"] += per_update
            state["stats"].append({k: round(v, 6) for k, v in stats.items()})
            if bar is not None:
                bar.update(per_update)
        state["train_returns"].append(slots.finished)
        if hasattr(slots.batch, "close"):
            slots.batch.close()
        state["wall_s"] += time.perf_counter() - t0
        state["chunk"] = c + 1
        state["curve"].append(evaluate_now())
        if bar is not None:
            bar.set_postfix(ret=f"{state['curve'][-1]['mean']:.1f}")
        tmp = work / f"chunk{c + 1}.pt.tmp"
        torch.save({"actor": actor.state_dict(), "critic": critic.state_dict(), "opt": opt.state_dict(),
                    "gen": gen.get_state(), "state": json.dumps(state)}, tmp)
        tmp.replace(work / f"chunk{c + 1}.pt")
        if state["curve"][-1]["mean"] > max(e["mean"] for e in state["curve"][:-1]):
            save_checkpoint(out / "best.pt", actor, encoder, policy, cfg, {"env_steps": state["env_steps"]})
    if bar is not None:
        bar.close()
    save_checkpoint(out / "final.pt", actor, encoder, policy, cfg, {"env_steps": state["env_steps"]})
    head.eval()
    final = evaluate(greedy(frozen, actor, cfg["unfreeze_last"]), cfg["env"], cfg["final_episodes"], cfg["eval_seed"])
    threshold = spec(cfg["env"]).reward_threshold  # None for a task without one: nothing to reach
    reached = None if threshold is None else next((e["env_steps"] for e in state["curve"] if e["mean"] >= threshold), None)
    result = {"env": cfg["env"], "head": cfg["head"], "start": state["curve"][0], "curve": state["curve"],
              "final": final["mean"], "final_std": final["std"], "final_episodes": cfg["final_episodes"],
              "threshold": threshold, "steps_to_threshold": reached, "env_steps": state["env_steps"],
              "train_seconds": state["wall_s"], "env_steps_per_s": state["env_steps"] / max(state["wall_s"], 1e-9),
              "train_returns": state["train_returns"], "stats": state["stats"], "resumed_from_chunk": resumed_from,
              "student": {"path": student_path, "sha256": identity["student_sha256"]},
              "encoder_sha256": policy.metadata["encoder_sha256"], "config": cfg}
    tmp = out / "result.json.tmp"
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(out / "result.json")
    return result


def run(args: argparse.Namespace) -> int:
    if bool(args.student) == bool(args.random_head):
        raise VkdError("pass exactly one of --student CKPT (the warm start) and --random-head HEAD (a fresh head)",
                       "e.g. vkd finetune --student runs/x/best.pt --env cartpole --steps 50000 --out runs/ft")
    cfg = _config(args)
    cfg["out"] = args.out
    out = Path(args.out)
    if (out / "result.json").is_file() and not args.force:
        raise VkdError(f"{out} already holds a finished fine-tuning", "choose another --out, raise --steps to go on "
                       "(with --force), or pass --force to write the result again")
    r = finetune(cfg)
    reached = ("no solved threshold for this task" if r["threshold"] is None else
               f"reached {r['threshold']:g} after {r['steps_to_threshold']} env steps" if r["steps_to_threshold"] is not None
               else f"never reached {r['threshold']:g}")
    print(f"{r['head']} on {r['env']}: start {r['start']['mean']:.1f}, final {r['final']:.1f} +- {r['final_std']:.1f} over "
          f"{r['final_episodes']} episodes after {r['env_steps']} env steps ({r['env_steps_per_s']:.0f} steps/s); {reached}; "
          f"wrote {out / 'final.pt'}")
    return 0
