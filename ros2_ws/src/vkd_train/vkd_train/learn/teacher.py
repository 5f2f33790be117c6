"""Visual teachers: ``vkd teacher --env ENV --seed N --route direct|staged --out PATH``.

``ENV``: cartpole, acrobot (the builtins, with their fast renderers) or any gymnasium id with
``rgb_array`` rendering and discrete actions (:mod:`vkd_env.envs`; e.g. ``LunarLander-v3``). The staged
route needs the env's vector state (a flat ``Box`` observation); its state PPO uses the RL Zoo's
hyperparameters where the zoo has the id (``ZOO_PPO``), SB3's PPO defaults otherwise.

``staged`` (the paper's Acrobot route; vkd uses it for both envs):

1. **state RL**: stable-baselines3 PPO on the v1 state env with RL-Zoo-style hyperparameters
   (Acrobot with the zoo's VecNormalize; the teacher keeps its observation statistics);
2. **visual bootstrap**: DAgger. A pixel student (NatureCNN with ``preprocess="invert_diff"`` + a linear
   policy layer) imitates the state teacher: round 0 is driven by the teacher with epsilon-random
   actions (labels stay the teacher's), later rounds by the greedy student; every visited state is
   labelled with the teacher's logits; the student trains on the aggregate with cross-entropy to the
   teacher's action plus KL to its distribution (Adam). Rounds stop once a 20-episode check on
   held-out seeds reaches the env's target (``CHECK_TARGET``; Acrobot: not before a round driven by
   the student, ``MIN_ROUNDS``); the best round by that check is kept;
3. **pixel-space finetuning**: PPO in the pixel env starting from the bootstrapped student, run
   only when the bootstrap misses the target (``--finetune-steps``), kept only if it improves.

``direct``: SB3 PPO with a NatureCNN CnnPolicy straight on the pixel env (4 stacked 84x84 frames).
Hours per seed on 2 cores; it works, but the shipped teachers come from the staged route.

Resumable: every finished stage/round is saved under ``<out>.work/`` (state teacher; after each round
the student, optimiser, random stream and that round's labelled frames; a JSON log); a rerun with
the same arguments continues after the last finished step on the whole aggregate, as if never
stopped (tested). The state PPO (1e6 steps for LunarLander: tens of minutes) also saves itself every
``STATE_SAVE_EVERY`` env steps and continues from there (its envs start new episodes; its wall time
then counts the continued part only). The result is written with
:func:`vkd_policy.policy.save_teacher` (frozen encoder + teacher head), atomically.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vkd_env.envs import ENV_IDS, _builtin, n_actions as actions_of, spec
from vkd_env.errors import VkdError
from vkd_env.vector import make_batch
from vkd_policy.encoder import NatureCNN, state_sha256
from vkd_policy.heads import TeacherHead
from vkd_policy.policy import save_teacher
from vkd_train.learn.evaluation import evaluate

PREPROCESS = "invert_diff"  # see vkd_policy.encoder; `vkd teacher --preprocess` sets it for its run
STATE_IDS = {"cartpole": "CartPole-v1", "acrobot": "Acrobot-v1"}
# RL-Zoo-style PPO settings (hyperparams/ppo.yml). Acrobot as the zoo has it, with VecNormalize
# (observations and rewards) and 1e6 steps (measured here, seed 0, greedy: -69.7 +- 10.2 after 1e6
# steps; without it -81.8 +- 10.4 after 2e5 and still ~-82 after 4e5). The teacher labels raw states: its
# observation statistics are frozen with it (``StateTeacher``).
STATE_PPO = {
    "cartpole": dict(n_envs=8, steps=100_000, normalize=False,
                     kwargs=dict(n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98, n_epochs=20, ent_coef=0.0,
                                 learning_rate=1e-3, clip_range=0.2)),
    "acrobot": dict(n_envs=16, steps=1_000_000, normalize=True,
                    kwargs=dict(n_steps=256, gae_lambda=0.94, gamma=0.99, n_epochs=4, ent_coef=0.0)),
}
# bootstrap stop: the 20-episode check must reach this before the target-size final evaluation
# (Acrobot: close to its state teacher, ~-73; the 20-episode check's standard error is ~3)
CHECK_TARGET = {"cartpole": 495.0, "acrobot": -78.0}
# ... and not before this many rounds: on Acrobot, round 0 (driven by the teacher) can pass the check
# and still fail on states only the student visits (measured: -75.9 +- 28.3 over 100 episodes)
MIN_ROUNDS = {"cartpole": 1, "acrobot": 2}
# RL Zoo's PPO hyperparameters (rl-baselines3-zoo hyperparams/ppo.yml; its LunarLander-v2 entry for v3,
# whose dynamics differ only in bug fixes) for gymnasium ids vkd ships no teacher for; any other id
# gets SB3's PPO defaults with 8 envs and 2e5 steps (DEFAULT_PPO).
ZOO_PPO = {
    "LunarLander-v3": dict(n_envs=16, steps=1_000_000, normalize=False,
                           kwargs=dict(n_steps=1024, batch_size=64, gae_lambda=0.98, gamma=0.999, n_epochs=4, ent_coef=0.01)),
    "MountainCar-v0": dict(n_envs=16, steps=1_000_000, normalize=True,
                           kwargs=dict(n_steps=16, gae_lambda=0.98, gamma=0.99, n_epochs=4, ent_coef=0.0)),
    "CartPole-v1": STATE_PPO["cartpole"],
    "Acrobot-v1": STATE_PPO["acrobot"],
}
DEFAULT_PPO = dict(n_envs=8, steps=200_000, normalize=False, kwargs=dict(gamma=0.99))


def state_id(env: str) -> str:
    """The gymnasium id of the env's vector-state version (a builtin's v1 env, else the id itself)."""
    name = _builtin(env)
    return STATE_IDS[name] if name is not None else env


#: ``vkd teacher --state-steps N``: the state PPO's env steps for this run (None: the table's)
STATE_STEPS: int | None = None
#: the state PPO saves itself this often (env steps) into the work dir, for an interrupted run to continue
STATE_SAVE_EVERY = 50_000


def state_ppo(env: str) -> dict:
    name = _builtin(env)
    cfg = STATE_PPO[name] if name is not None else ZOO_PPO.get(env, DEFAULT_PPO)
    return cfg if STATE_STEPS is None else {**cfg, "steps": STATE_STEPS}


def check_target(env: str) -> float:
    """The 20-episode check a DAgger round must reach to stop early: a builtin's own, else the env's
    reward threshold (no threshold: every round runs)."""
    name = _builtin(env)
    if name is not None:
        return CHECK_TARGET[name]
    threshold = spec(env).reward_threshold
    return float("inf") if threshold is None else threshold


def min_rounds(env: str) -> int:
    name = _builtin(env)
    return MIN_ROUNDS[name] if name is not None else 2


def pixel_env_maker(env: str):
    """What SB3's ``make_vec_env`` takes for the pixel env: a builtin's vkd id, else a maker of vkd/Pixels-v0."""
    name = _builtin(env)
    if name is not None:
        return ENV_IDS[name]
    import vkd_env

    return lambda: vkd_env.make(env)


def tqdm_callback(total: int, desc: str, save_to: Path | None = None, save_every: int = 0, after_save=None):
    """An SB3 callback showing a tqdm bar of env steps (SB3's own bar needs rich as well), and
    saving the model to ``save_to`` (atomically) once ``save_every`` steps have passed, at the start of a
    rollout (after the last one's update: a save never holds steps it has not learned from), and at the
    end, for resuming; ``after_save(model)`` then saves what the model needs besides itself."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class Bar(BaseCallback):
        def _on_training_start(self):
            self.bar = tqdm(total=total, desc=desc, unit="step", mininterval=2.0, initial=min(self.num_timesteps, total))
            self.saved_at = self.num_timesteps

        def _save(self):
            tmp = save_to.with_name(save_to.stem + ".tmp.zip")
            self.model.save(tmp)
            tmp.replace(save_to)
            if after_save is not None:
                after_save(self.model)
            self.saved_at = self.num_timesteps

        def _on_rollout_start(self):
            if save_to is not None and save_every and self.num_timesteps - self.saved_at >= save_every:
                self._save()

        def _on_step(self):
            self.bar.n = min(self.num_timesteps, total)
            self.bar.refresh() if self.n_calls % 64 == 0 else None
            return True

        def _on_training_end(self):
            self.bar.n = min(self.num_timesteps, total)
            self.bar.close()
            if save_to is not None:
                self._save()

    return Bar()


def quiet_logger():
    """An SB3 logger that writes nothing: without one, every ``learn()`` makes a ``/tmp/SB3-<date>`` folder
    (SB3's default logger with no folder given) and leaves it behind; vkd logs through :class:`Log`."""
    from stable_baselines3.common.logger import Logger

    return Logger(folder=None, output_formats=[])


class Log:
    """Progress lines to stdout and a JSON log next to the work files."""

    def __init__(self, path: Path):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)

    def __call__(self, event: str, **fields) -> None:
        fields = {"t": round(time.time(), 3), "event": event, **fields}
        with open(self.path, "a") as f:
            f.write(json.dumps(fields) + "\n")
        shown = ", ".join(f"{k}={v}" for k, v in fields.items() if k not in ("t", "event"))
        print(f"[teacher] {event}: {shown}", flush=True)


class StateTeacher:
    """A state-based PPO teacher and, if it was trained with VecNormalize, its frozen observation
    statistics: ``logits(states)`` takes raw env states."""

    def __init__(self, model, obs_norm: dict | None = None):
        self.model, self.obs_norm = model, obs_norm

    def logits(self, states: np.ndarray) -> np.ndarray:
        obs = np.asarray(states, dtype=np.float64)
        if self.obs_norm is not None:
            n = self.obs_norm
            obs = np.clip((obs - n["mean"]) / np.sqrt(n["var"] + n["epsilon"]), -n["clip"], n["clip"])
        with torch.no_grad():
            return self.model.policy.get_distribution(torch.as_tensor(obs, dtype=torch.float32)).distribution.logits.numpy()


def state_teacher(env: str, seed: int, work: Path, log: Log) -> StateTeacher:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    path, norm_path = work / "state_teacher.zip", work / "state_teacher_obs_norm.json"
    cfg = state_ppo(env)
    if path.is_file() and (norm_path.is_file() or not cfg["normalize"]):
        log("state_teacher", status="resumed", path=str(path))
        obs_norm = {k: np.asarray(v) for k, v in json.loads(norm_path.read_text()).items()} if cfg["normalize"] else None
        return StateTeacher(PPO.load(path, device="cpu"), obs_norm)
    # saved every STATE_SAVE_EVERY steps, so an interrupted run continues from there (not bit-exact: the
    # resumed envs start new episodes); the model, then a JSON that names its step count and holds the
    # VecNormalize statistics and the wall time so far: the JSON marks the pair complete
    partial, marker = work / "state_teacher.partial.zip", work / "state_teacher.partial.json"
    venv = make_vec_env(state_id(env), n_envs=cfg["n_envs"], seed=seed)
    if cfg["normalize"]:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=cfg["kwargs"]["gamma"])
    saved = _load_partial(partial, marker, venv, cfg, log)
    done, wall_before = (saved["num_timesteps"], saved["wall_s"]) if saved else (0, 0.0)
    if saved:
        model = PPO.load(partial, env=venv, device="cpu")
        # load() reseeds the envs and random streams with the run's first seed: the continued run
        # would replay the episodes it started with (seen: VecNormalize statistics equal to 1e-7)
        model.set_random_seed(seed + done)
        log("state_teacher", status="resumed", env_steps_done=done, path=str(partial))
    else:
        model = PPO("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **cfg["kwargs"])
    start = time.perf_counter()

    def save_marker(model) -> None:
        stats = None
        if cfg["normalize"]:
            v = model.get_env()
            stats = {f"{name}_{k}": np.asarray(getattr(getattr(v, f"{name}_rms"), k)).tolist()
                     for name in ("obs", "ret") for k in ("mean", "var", "count")}
        tmp = marker.with_suffix(".tmp")
        tmp.write_text(json.dumps({"num_timesteps": int(model.num_timesteps), "vecnormalize": stats,
                                   "wall_s": round(wall_before + time.perf_counter() - start, 1)}))
        tmp.replace(marker)

    model.set_logger(quiet_logger())
    model.learn(max(0, cfg["steps"] - done), reset_num_timesteps=False,
                callback=tqdm_callback(cfg["steps"], "state teacher (PPO)", partial, STATE_SAVE_EVERY, save_marker))
    obs_norm = None
    if cfg["normalize"]:
        obs_norm = {"mean": venv.obs_rms.mean, "var": venv.obs_rms.var, "epsilon": np.asarray(venv.epsilon),
                    "clip": np.asarray(venv.clip_obs)}
        tmp = norm_path.with_suffix(".tmp")
        tmp.write_text(json.dumps({k: np.asarray(v).tolist() for k, v in obs_norm.items()}))
        tmp.replace(norm_path)
    model.save(path)  # last: a state_teacher.zip means the teacher (and its statistics) are complete
    log("state_teacher", status="trained", env_steps=cfg["steps"], env_steps_resumed_from=done,
        wall_s=round(wall_before + time.perf_counter() - start, 1))
    return StateTeacher(model, obs_norm)


def _load_partial(partial: Path, marker: Path, venv, cfg: dict, log: Log) -> dict | None:
    """The periodic save of an interrupted state PPO (its JSON marker; ``venv``'s VecNormalize set from
    it), or None to start over: no save, or a save cut between its two files (the model newer than its
    marker, logged). A damaged file is refused, naming it."""
    from stable_baselines3 import PPO

    if not (partial.is_file() and marker.is_file()):
        return None
    try:
        saved = json.loads(marker.read_text())
        steps = int(PPO.load(partial, device="cpu").num_timesteps)
        stats = saved["vecnormalize"]
        if cfg["normalize"]:
            for name in ("obs", "ret"):
                rms = getattr(venv, f"{name}_rms")
                mean, var = (np.asarray(stats[f"{name}_{k}"], np.float64) for k in ("mean", "var"))
                if mean.shape != rms.mean.shape or var.shape != rms.var.shape:
                    raise ValueError(f"{name} statistics of shape {mean.shape}, not {rms.mean.shape}")
                rms.mean, rms.var, rms.count = mean, var, float(stats[f"{name}_count"])
        wanted = int(saved["num_timesteps"])
        saved["wall_s"] = float(saved.get("wall_s", 0.0))
    except Exception as error:  # a truncated zip, bad JSON, missing keys, wrong shapes
        raise VkdError(f"the state PPO's periodic save in {partial.parent} is damaged ({type(error).__name__}: {error})",
                       f"remove {partial} and {marker} to train the state teacher from the start") from None
    if steps != wanted:
        log("state_teacher", status="warning", message=f"the last periodic save was cut between its files (model at "
            f"{steps} steps, statistics at {wanted}): the state PPO starts over")
        return None
    saved["num_timesteps"] = steps
    return saved


def state_logits(teacher, states: np.ndarray) -> np.ndarray:
    """The state teacher's action logits at raw env states (a ``StateTeacher`` or a bare SB3 PPO model)."""
    if isinstance(teacher, StateTeacher):
        return teacher.logits(states)
    return StateTeacher(teacher).logits(states)


class Student(torch.nn.Module):
    def __init__(self, n_actions: int):
        super().__init__()
        self.encoder = NatureCNN(preprocess=PREPROCESS)
        self.head = TeacherHead(n_actions)

    def forward(self, obs):
        return self.head(self.encoder(obs))

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        self.eval()
        return self(torch.as_tensor(obs)).argmax(1).numpy()


def collect(env: str, seed: int, steps: int, teacher, student: Student | None, eps: float, rng) -> tuple:
    """Roll out (teacher if student is None, else the student) with eps-random actions;
    return observations and the state teacher's logits at every visited state."""
    batch = make_batch(env, 8)
    episode = 0
    states = batch.reset(range(8), [seed * 1_000_003 + k for k in range(8)])
    episode = 8
    obs_out, logit_out = [], []
    while len(obs_out) * 8 < steps:
        t_logits = state_logits(teacher, states)
        obs_out.append(batch.obs.copy())
        logit_out.append(t_logits)
        actions = t_logits.argmax(1) if student is None else student.act(batch.obs)
        random = rng.random(8) < eps
        actions = np.where(random, rng.integers(batch.n_actions, size=8), actions)
        states, _, term, trunc = batch.step(range(8), actions)
        for i in np.flatnonzero(term | trunc):
            states[i] = batch.reset([i], [seed * 1_000_003 + episode])[0]
            episode += 1
    return np.concatenate(obs_out), np.concatenate(logit_out).astype(np.float32)


def train_student(student: Student, opt, obs: np.ndarray, logits: np.ndarray, updates: int, rng) -> float:
    student.train()
    teacher_p = torch.softmax(torch.as_tensor(logits), 1)
    target = teacher_p.argmax(1)
    total = 0.0
    for _ in range(updates):
        idx = rng.integers(len(obs), size=128)
        out = student(torch.as_tensor(obs[idx]))
        log_p = F.log_softmax(out, 1)
        loss = F.cross_entropy(out, target[idx]) + F.kl_div(log_p, teacher_p[idx], reduction="batchmean")
        opt.zero_grad()
        loss.backward()
        opt.step()
        total += loss.item()
    return total / updates


def save_round_data(work: Path, r: int, obs: np.ndarray, logits: np.ndarray) -> None:
    """One DAgger round's frames and teacher logits (compressed: frames are mostly background)."""
    tmp = work / f"dagger_data{r:02d}.tmp.npz"
    np.savez_compressed(tmp, obs=obs, logits=logits)
    tmp.replace(work / f"dagger_data{r:02d}.npz")


def load_rounds(work: Path, rounds: int) -> tuple[list, list, list[int]]:
    """The aggregate of rounds ``0..rounds-1`` saved by :func:`save_round_data`, and the rounds missing."""
    data_obs, data_logits, missing = [], [], []
    for r in range(rounds):
        path = work / f"dagger_data{r:02d}.npz"
        if not path.is_file():
            missing.append(r)
            continue
        with np.load(path) as data:
            data_obs.append(data["obs"])
            data_logits.append(data["logits"])
    return data_obs, data_logits, missing


def bootstrap(env: str, seed: int, teacher, work: Path, log: Log, rounds: int, updates: int) -> Student:
    n_actions = actions_of(env)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    student = Student(n_actions)
    opt = torch.optim.Adam(student.parameters(), lr=1e-3)
    # later rounds refine on a growing aggregate: a smaller step keeps round 1's skill
    best, best_score = None, -np.inf
    data_obs, data_logits = [], []
    done_rounds = sorted(work.glob("dagger_round*.pt"))
    start_round = 0
    if done_rounds:
        state = torch.load(done_rounds[-1], weights_only=True)
        student.load_state_dict(state["student"])
        best_score = float(state["best_score"])
        best = Student(n_actions)
        best.load_state_dict(state["best"])
        start_round = int(state["round"]) + 1
        if "opt" in state:  # older work dirs lack these; they resume with a fresh optimiser and random stream
            opt.load_state_dict(state["opt"])
            rng.bit_generator.state = json.loads(state["rng"])
        data_obs, data_logits, missing = load_rounds(work, start_round)
        log("bootstrap", status="resumed", round=start_round, best_check=best_score, aggregate_frames=sum(map(len, data_obs)))
        if missing:
            log("bootstrap", status="warning", message=f"no saved data for rounds {missing} (an older work dir): "
                "the aggregate continues without them")
        if best_score >= check_target(env) and start_round >= min(min_rounds(env), rounds):
            return best
    for r in range(start_round, rounds):
        t0 = time.perf_counter()
        driver = None if r == 0 else student
        obs, logits = collect(env, seed + 17 * r, 8000 if r == 0 else 5000, teacher, driver, 0.2 if r == 0 else 0.05, rng)
        data_obs.append(obs)
        data_logits.append(logits)
        all_obs, all_logits = np.concatenate(data_obs), np.concatenate(data_logits)
        for group in opt.param_groups:
            group["lr"] = 1e-3 if r == 0 else 5e-4
        loss = train_student(student, opt, all_obs, all_logits, updates, rng)
        check = evaluate(student.act, env, episodes=20, seed=10_000 + 100 * seed + 20 * r)
        if check["mean"] > best_score:
            best_score = check["mean"]
            best = Student(n_actions)
            best.load_state_dict(student.state_dict())
        # the round's data first, then the checkpoint that says the round is done (a resume needs both)
        save_round_data(work, r, obs, logits)
        tmp = work / f"dagger_round{r:02d}.pt.tmp"  # a Ctrl-C while saving leaves no half-written round
        torch.save({"round": r, "student": student.state_dict(), "best": best.state_dict(), "best_score": best_score,
                    "opt": opt.state_dict(), "rng": json.dumps(rng.bit_generator.state)}, tmp)
        tmp.replace(work / f"dagger_round{r:02d}.pt")
        log("bootstrap", round=r, frames=len(all_obs), loss=round(loss, 4), check_mean=round(check["mean"], 1),
            check_std=round(check["std"], 1), wall_s=round(time.perf_counter() - t0, 1))
        if best_score >= check_target(env) and r + 1 >= min_rounds(env):
            break
    return best


def finetune(env: str, seed: int, student: Student, steps: int, log: Log, work: Path | None = None,
             stage: str = "finetune") -> Student:
    """PPO in the pixel env from ``student`` (SB3, custom NatureCNN extractor). With ``work``, the
    PPO model is saved every 10 240 steps to ``work/<stage>_ppo_<start>.zip`` (``start``: a hash of
    the student it started from) and a rerun continues from it."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    import vkd_env

    class Extractor(BaseFeaturesExtractor):
        def __init__(self, observation_space, features_dim=512):
            super().__init__(observation_space, features_dim)
            self.net = NatureCNN(preprocess=PREPROCESS)

        def forward(self, obs):
            return self.net(obs)

    vkd_env.register()
    venv = make_vec_env(pixel_env_maker(env), n_envs=8, seed=seed)
    # the saved model belongs to the student it started from (a later run with more DAgger rounds
    # finetunes another student and must not pick this one up)
    start_id = state_sha256(student.state_dict())[:12]
    saved = work / f"{stage}_ppo_{start_id}.zip" if work is not None else None
    policy_kwargs = dict(features_extractor_class=Extractor, normalize_images=False, net_arch=[])
    if saved is not None and saved.is_file():
        model = PPO.load(saved, env=venv, device="cpu", custom_objects={"policy_kwargs": policy_kwargs})
        log(stage, status="resumed", env_steps_done=int(model.num_timesteps))
    else:
        model = PPO("CnnPolicy", venv, seed=seed, device="cpu", verbose=0, n_steps=128, batch_size=256, n_epochs=4,
                    learning_rate=1e-4, clip_range=0.1, ent_coef=0.0, policy_kwargs=policy_kwargs)
        model.policy.features_extractor.net.load_state_dict(student.encoder.state_dict())
        model.policy.action_net.load_state_dict(student.head.action_net.state_dict())
    start, done_before = time.perf_counter(), int(model.num_timesteps)
    remaining = max(0, steps - done_before)
    if remaining:
        model.set_logger(quiet_logger())
        model.learn(remaining, callback=tqdm_callback(steps, f"pixel PPO ({stage})", saved, 10_240),
                    reset_num_timesteps=False)
    tuned = Student(student.head.action_net.out_features)
    tuned.encoder.load_state_dict(model.policy.features_extractor.net.state_dict())
    tuned.head.action_net.load_state_dict(model.policy.action_net.state_dict())
    wall = time.perf_counter() - start
    log(stage, env_steps=steps, wall_s=round(wall, 1), steps_per_s=round((steps - done_before) / max(wall, 1e-9), 1))
    return tuned


def direct(env: str, seed: int, steps: int, log: Log, work: Path | None = None) -> Student:
    """Online visual RL from pixels: SB3 PPO CnnPolicy (NatureCNN, 512 features), resumable."""
    torch.manual_seed(seed)  # before the student exists: its initial weights (and their hash) follow the seed
    student = Student(actions_of(env))
    return finetune(env, seed, student, steps, log, work, stage="direct")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists() and not args.force:
        raise VkdError(f"{out} already exists", "choose another --out, or pass --force to replace it")
    task = spec(args.env)  # unknown ids, no rgb_array render, continuous actions: refused before any work
    if args.route == "staged" and _builtin(args.env) is None:
        import vkd_env

        probe = vkd_env.make(args.env)
        flat = probe.unwrapped.state_space is not None
        probe.close()
        if not flat:
            raise VkdError(f"--route staged needs {args.env}'s vector state (a flat Box observation) for its state "
                           "teacher, and this env has none", "use --route direct (PPO from pixels)")
    torch.set_num_threads(max(1, args.threads))
    global PREPROCESS, STATE_STEPS
    PREPROCESS = getattr(args, "preprocess", "invert_diff")  # every student, extractor and the saved teacher of this run use it
    STATE_STEPS = getattr(args, "state_steps", None)
    work = Path(str(out) + ".work")
    log = Log(work / "log.jsonl")
    config = {"env": args.env, "seed": args.seed, "route": args.route, "rounds": args.rounds,
              "updates": args.updates, "finetune_steps": args.finetune_steps, "direct_steps": args.direct_steps}
    config["preprocess"] = PREPROCESS
    if args.route == "staged":  # a work dir's state teacher must be this one (older work dirs: another)
        config["state_teacher"] = {k: state_ppo(args.env)[k] for k in ("steps", "normalize")}
    saved = work / "config.json"
    # --rounds, --finetune-steps and --direct-steps only bound what is still to come: a resume may
    # raise them (e.g. more DAgger rounds for a seed that missed its target); the rest must match.
    growable = ("rounds", "finetune_steps", "direct_steps")
    if saved.is_file():
        before = json.loads(saved.read_text())
        if {k: v for k, v in before.items() if k not in growable} != {k: v for k, v in config.items() if k not in growable}:
            raise VkdError(f"{work} holds a run with another configuration ({saved.read_text().strip()})",
                           f"rerun with the same arguments to resume (only --rounds, --finetune-steps and --direct-steps may change), "
                           f"or remove {work} to start over")
    work.mkdir(parents=True, exist_ok=True)
    saved.write_text(json.dumps(config))
    log("start", **config)
    env_steps = 0
    if args.route == "staged":
        teacher = state_teacher(args.env, args.seed, work, log)
        env_steps += state_ppo(args.env)["steps"]
        student = bootstrap(args.env, args.seed, teacher, work, log, args.rounds, args.updates)
        rounds_done = len(list(work.glob("dagger_round*.pt")))
        env_steps += 8000 + 5000 * max(rounds_done - 1, 0)
        check = evaluate(student.act, args.env, episodes=20, seed=20_000 + args.seed)
        if check["mean"] < check_target(args.env) and args.finetune_steps > 0:
            tuned = finetune(args.env, args.seed, student, args.finetune_steps, log, work)
            env_steps += args.finetune_steps
            check_t = evaluate(tuned.act, args.env, episodes=20, seed=20_000 + args.seed)
            log("finetune_check", before=check["mean"], after=check_t["mean"])
            if check_t["mean"] > check["mean"]:
                student = tuned
        else:
            log("finetune", status="skipped", reason=f"bootstrap check {check['mean']:.1f} already >= {check_target(args.env)}"
                if check["mean"] >= check_target(args.env) else "--finetune-steps 0")
    else:
        student = direct(args.env, args.seed, args.direct_steps, log, work)
        env_steps += args.direct_steps
    episodes = getattr(args, "eval_episodes", 100)
    final = evaluate(student.act, args.env, episodes=episodes, seed=args.eval_seed, progress=True, desc="final evaluation")
    # wall time of the whole training, earlier (resumed) runs included: the stages' own times
    earlier = [json.loads(line) for line in open(work / "log.jsonl")]
    wall = sum(e.get("wall_s", 0.0) for e in earlier if e["event"] in ("state_teacher", "bootstrap", "finetune", "direct")
               and e.get("status") != "resumed") + final["wall_s"]
    config.update(env_steps=env_steps, wall_s=round(wall, 1), eval_mean=final["mean"], eval_std=final["std"],
                  eval_seed=args.eval_seed, eval_episodes=episodes, threads=args.threads)
    save_teacher(out, student.encoder, student.head, task.id, config)
    log("done", out=str(out), eval_mean=round(final["mean"], 2), eval_std=round(final["std"], 2), env_steps=env_steps,
        wall_s=round(wall, 1), solved=None if task.reward_threshold is None else final["mean"] >= task.reward_threshold)
    return 0
